"""benchmarks/render_cost.py, the one way the benchmarks measure render cost: the interleaved rounds, the
minimum over them, the spread, and that only the variant being timed renders (bpy-free: the render is faked)."""

from __future__ import annotations

import pathlib
import sys
import types

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "benchmarks"))

import render_cost as rc  # noqa: E402


def _scene(x=10, y=5, pct=100):
    return types.SimpleNamespace(name="S", render=types.SimpleNamespace(resolution_x=x, resolution_y=y,
                                                                        resolution_percentage=pct),
                                 cycles=types.SimpleNamespace(shading_system=None, samples=0))


def test_min_over_interleaved_rounds_and_only_the_timed_plane_renders(monkeypatch):
    scene = _scene()
    a, b = types.SimpleNamespace(hide_render=False), types.SimpleNamespace(hide_render=False)
    variants = {"a": rc.Variant(a, True), "b": rc.Variant(b, False)}
    # per (variant, round): the times at S1 and S2; a burst of load in round 0 for b and round 1 for a
    plan = {"a": [(1.0, 3.0), (1.5, 4.0), (1.2, 3.1)], "b": [(2.0, 9.0), (1.0, 5.0), (1.1, 5.5)]}
    seen, calls = [], {"a": 0, "b": 0}

    def fake(sc, samples):
        on = [n for n, v in variants.items() if not v.plane.hide_render]
        assert len(on) == 1 and sc.cycles.shading_system == variants[on[0]].osl
        seen.append(on[0])
        if samples == 1:
            return 0.5
        rnd, which = divmod(calls[on[0]], 2)
        calls[on[0]] += 1
        return plan[on[0]][rnd][which]

    monkeypatch.setattr(rc, "time_render", fake)
    costs = rc.measure(scene, variants, (2, 6), rounds=3, progress=False)
    assert seen == ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3 + ["a"] * 3 + ["b"] * 3   # interleaved
    pixels = 50
    assert costs["a"].us == pytest.approx((3.0 - 1.0) / (4 * pixels) * 1e6)
    assert costs["b"].us == pytest.approx((5.0 - 1.0) / (4 * pixels) * 1e6)
    assert costs["a"].spread == pytest.approx(2.5 / 1.9) and costs["b"].spread == pytest.approx(7.0 / 4.0)
    assert costs["b"].ratio(costs["a"]) == pytest.approx(2.0)
    assert not a.hide_render and not b.hide_render   # restored


def test_bad_sample_counts_and_a_zero_baseline():
    with pytest.raises(ValueError, match="0 < S1 < S2"):
        rc.measure(_scene(), {}, (6, 6))
    assert rc.Cost(1.0, 1.0).ratio(rc.Cost(0.0, 1.0)) != rc.Cost(1.0, 1.0).ratio(rc.Cost(0.0, 1.0))   # NaN


def test_a_plane_copy_renders_and_its_template_does_not():
    class Obj(types.SimpleNamespace):
        def copy(self):
            return Obj(**vars(self))

    class Mesh(types.SimpleNamespace):
        def copy(self):
            return Mesh(materials=list(self.materials))

    linked = []
    scene = types.SimpleNamespace(collection=types.SimpleNamespace(objects=types.SimpleNamespace(link=linked.append)))
    template = Obj(hide_render=False, name="Plane", data=Mesh(materials=["m"]))
    copy = rc.plane_copy(scene, template, "variant")
    assert template.hide_render and not copy.hide_render and linked == [copy]
    assert copy.name == "variant" and copy.data is not template.data and copy.data.materials == []
