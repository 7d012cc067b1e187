# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost per camera sample, measured one way for every benchmark that quotes one (bench_render,
bench_closure_render, bench_closure_parts, sweep, and through them bench_presets and the presets' tooltips).

The scene: a plane filling an orthographic frame (``bpy_scene.reset_scene``), CPU. Each material under test
sits on its own copy of the plane at the same place, and only the one being timed renders
(``hide_render`` on the others), so materials that change the scene (the exact key-light mode's light
linking excludes its own object) cannot change the others' light. Each variant renders once at 1 sample
(scene sync, shader compilation, OSL JIT), then at S1 and S2 samples; ``t`` is the process CPU time (all
render threads together), so the figures hold on a shared machine. The rounds interleave the variants
(a burst of load hits all of them), and the cost is

    (min over rounds of t(S2) - min over rounds of t(S1)) / ((S2 - S1) * pixels)

(load only ever adds time). ``spread`` is the slowest round's ``t(S2) - t(S1)`` over the fastest's: how far
one round alone could have been off. Ratios are taken against a Principled BSDF under the same shading
system, measured in the same rounds.
"""

from __future__ import annotations

import dataclasses
import sys
import time


@dataclasses.dataclass(frozen=True)
class Cost:
    us: float        # CPU microseconds per camera sample and pixel
    spread: float    # slowest round's t(S2) - t(S1) over the fastest's (1 = no spread)

    def ratio(self, base: Cost) -> float:
        """This cost over ``base``'s, NaN when ``base`` is 0 (a render too short for the CPU clock)."""
        return self.us / base.us if base.us > 0 else float("nan")


@dataclasses.dataclass
class Variant:
    plane: object    # the plane object that renders for this variant
    osl: bool        # Cycles' shading system: OSL on or off


def add_arguments(parser, resolution: int = 64, samples: tuple[int, int] = (4, 36)) -> None:
    """The options every render-cost benchmark takes: ``--resolution``, ``--samples S1 S2``, ``--threads``,
    ``--rounds``."""
    parser.add_argument("--resolution", type=int, default=resolution, help="pixels (and texels) per side")
    parser.add_argument("--samples", type=int, nargs=2, default=samples, metavar=("S1", "S2"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (benchmarks/render_cost.py)")


def plane_copy(scene, plane, name: str):
    """A copy of ``plane`` (its own mesh, so its own material slots) at the same place, in ``scene``. The
    template stops rendering: every material under test sits on a copy, and the template would cover it."""
    plane.hide_render = True
    obj = plane.copy()
    obj.data = plane.data.copy()
    obj.data.materials.clear()
    obj.name = name
    obj.hide_render = False
    scene.collection.objects.link(obj)
    return obj


def principled(plane):
    """A default Principled BSDF on ``plane``: the baseline."""
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.get("bench principled") or bpy.data.materials.new("bench principled")
    if mat.node_tree is None:
        mat.use_nodes = True
    plane.data.materials.clear()
    plane.data.materials.append(mat)
    return mat


def time_render(scene, samples: int) -> float:
    """Process CPU seconds of one render of ``scene`` at ``samples`` samples."""
    import bpy  # noqa: PLC0415

    scene.cycles.samples = samples
    t0 = time.process_time()
    bpy.ops.render.render(write_still=False, scene=scene.name)
    return time.process_time() - t0


def _solo(scene, variants: dict[str, Variant], name: str) -> None:
    for other in variants.values():
        other.plane.hide_render = other.plane is not variants[name].plane
    scene.cycles.shading_system = variants[name].osl


def measure(scene, variants: dict[str, Variant], samples: tuple[int, int], rounds: int = 3,
            progress: bool = True) -> dict[str, Cost]:
    """:class:`Cost` of each variant (see the module docstring)."""
    s1, s2 = samples
    if not 0 < s1 < s2:
        raise ValueError(f"samples must be 0 < S1 < S2, got {s1}, {s2}")
    pct = scene.render.resolution_percentage / 100.0
    pixels = round(scene.render.resolution_x * pct) * round(scene.render.resolution_y * pct)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
    for rnd in range(rounds):
        for name in variants:
            _solo(scene, variants, name)
            time_render(scene, 1)
            times[name].append((time_render(scene, s1), time_render(scene, s2)))
        if progress:
            print(f"render cost: round {rnd + 1} / {rounds}", file=sys.stderr, flush=True)
    for v in variants.values():
        v.plane.hide_render = False
    out = {}
    for name, ts in times.items():
        delta = max(min(t2 for _, t2 in ts) - min(t1 for t1, _ in ts), 0.0)
        per_round = [max(t2 - t1, 1e-9) for t1, t2 in ts]
        out[name] = Cost(delta / ((s2 - s1) * pixels) * 1e6, max(per_round) / min(per_round))
    return out


def spread_note(costs: dict[str, Cost], rounds: int) -> str:
    """One line for a table's foot: the method and the largest spread."""
    worst = max(c.spread for c in costs.values())
    return (f"Min over {rounds} interleaved rounds (benchmarks/render_cost.py); one round alone was up to "
            f"{worst:.2f} x another.")
