# SPDX-License-Identifier: GPL-3.0-or-later
"""Where closure mode's render time goes: the closure material with one part changed or taken away at a time.

    python benchmarks/bench_closure_parts.py [--resolution 128] [--samples 4 132] [--rounds 3] [--variants ...]
    blender -b --python benchmarks/bench_closure_parts.py -- [same options]

Method: benchmarks/render_cost.py, as every render cost the benchmarks quote (a plane filling an
orthographic frame, random latents from float images, one sun, process CPU time at two sample counts,
interleaved rounds, the minimum over them).

Variants (none is a product option), each against ``as built``:

* ``one sum per output``: the decoder's loops as they were generated before, one running sum per output
  (``osl_source.mlp_loops(block=1)``: the same arithmetic in the same order);
* ``sums of 4 outputs``: ``block=4`` instead of the shipped 8;
* ``frame from the nodes``: the frame read from the Tangent and Normal Map nodes' outputs, as before,
  instead of the shader's own attribute reads (``osl_source.frame_lines``);
* ``no frame``: no tangent at all (the shader's dPdu fallback, right-handed);
* ``OSL closures only``: without the Mix Shader and the closure node group (what SVM renders);
* ``no lobe decoder``: the decoder's layers replaced by a copy of the latents (the head, the closures and
  the reads stay);
* ``Lambert for the ramp``: ``diffuse_ramp`` replaced by ``diffuse``;
* ``no GGX lobe``: the microfacet closure left out (its parameters are still computed).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_closure_render as bcr  # noqa: E402
import bench_output  # noqa: E402
import bpy_scene as bs  # noqa: E402
import render_cost as rc  # noqa: E402

VARIANTS = ("as built", "one sum per output", "sums of 4 outputs", "frame from the nodes", "no frame",
            "OSL closures only", "no lobe decoder", "Lambert for the ramp", "no GGX lobe")
_LAYER = re.compile(r"for \(int o = (\d+); o < (\d+); (?:\+\+o|o \+= \d+)\) \{ /\* layer")
_MLP = re.compile(r"(nbtf_stereographic\(wo, [^\n]*\n)(.*?)(\n\s*color scale)", re.S)
_FRAME = re.compile(r"    matrix o2w = .*?float handed = [^\n]*", re.S)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--samples", type=int, nargs=2, default=(4, 132), metavar=("S1", "S2"))
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--lobe-hidden", type=int, nargs="+", default=(32, 32))
    p.add_argument("--ramps", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variants", nargs="+", choices=VARIANTS, help="only these (default: all)")
    p.add_argument("--markdown")
    return p


def _edit_source(script, variant: str, dec) -> None:
    osl_source = bs.load("osl.osl_source")
    src = script.script.as_string()
    if variant == "no lobe decoder":   # each layer's loop becomes a copy of its input (the latents)
        src = _LAYER.sub(lambda m: f"for (int o = {m.group(1)}; o < {m.group(2)}; ++o) {{ y[o] = x[o % 8]; }} "
                                   f"if (0) {m.group(0)}", src)
    elif variant in ("one sum per output", "sums of 4 outputs"):   # the decoder's loops with another block
        block = 1 if variant == "one sum per output" else 4
        loops, _ = osl_source.mlp_loops(dec.weights, dec.latent_dim + 2, "nbtf_raw(acc)", "    ", block=block)
        src = _MLP.sub(lambda m: m.group(1) + "\n".join(loops) + m.group(3), src, count=1)
    elif variant == "frame from the nodes":
        src = _FRAME.sub(lambda m: "    vector t = nbtf_tangent(n, Tangent, dPdu);\n"
                                   "    float handed = dot(cross(n, t), Bitangent) < 0.0 ? -1.0 : 1.0;", src, count=1)
    elif variant == "no frame":
        src = _FRAME.sub(lambda m: "    vector t = nbtf_tangent(n, vector(0.0), dPdu);\n    float handed = 1.0;",
                         src, count=1)
    elif variant == "Lambert for the ramp":
        src = src.replace("diffuse_ramp(axis, knots)", "diffuse(axis)")
    elif variant == "no GGX lobe":
        src = src.replace("result += tint * microfacet", "if (0) result += tint * microfacet")
    else:
        return
    if src == script.script.as_string():
        raise SystemExit(f"variant {variant!r}: the closure shader no longer has the text it edits")
    script.script.from_string(src)
    bs.load("blender_addon.bpy_env").compile_script_node(script)


def _variant(material, lobes_mod, plane, args, variant: str) -> None:
    asset = bcr.closure_asset(lobes_mod, args.resolution, name=f"parts {variant}", lobe_hidden=args.lobe_hidden,
                              ramps=args.ramps)
    mat = material.build_material(asset, plane, mode="closure")
    mat.name = f"parts {variant}"
    nt = mat.node_tree
    script = nt.nodes["NBTF Closures"]
    if variant == "OSL closures only":
        out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        nt.links.new(script.outputs["BSDF"], out.inputs["Surface"])
        for node in [n for n in nt.nodes if n.bl_idname == "ShaderNodeGroup"] + [nt.nodes["NBTF Mix"]]:
            nt.nodes.remove(node)
    _edit_source(script, variant, asset.lobe_decoder)


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    material = bs.load("blender_addon.material")
    lobes_mod = bs.load("trainer.core.lobes")
    r, (s1, s2) = args.resolution, args.samples
    scene, plane = bcr._scene(r, 1, args.threads)
    obj = rc.plane_copy(scene, plane, "Principled BSDF")
    rc.principled(obj)
    variants = {"Principled BSDF": rc.Variant(obj, True)}
    for v in ["as built"] + [v for v in args.variants or VARIANTS if v != "as built"]:
        obj = rc.plane_copy(scene, plane, v)
        _variant(material, lobes_mod, obj, args, v)
        variants[v] = rc.Variant(obj, True)
    costs = rc.measure(scene, variants, (s1, s2), args.rounds)

    base, built = costs["Principled BSDF"], costs["as built"]
    lines = [f"Closure mode's parts, {r} x {r} px, samples {s1} -> {s2}, {args.threads} threads, OSL, one sun, "
             f"lobe decoder {'x'.join(map(str, args.lobe_hidden))}, {args.ramps} ramp(s) + GGX", "",
             "| material | us / sample | x Principled | saved against as built (us) |", "|---|---:|---:|---:|"]
    for name, c in costs.items():
        saved = "" if name in ("Principled BSDF", "as built") else f"{built.us - c.us:.2f}"
        lines.append(f"| {name} | {c.us:.3f} | {c.ratio(base):.2f} | {saved} |")
    lines += ["", rc.spread_note(costs, args.rounds)]
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
