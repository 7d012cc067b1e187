# SPDX-License-Identifier: GPL-3.0-or-later
"""What one shader node costs under Cycles SVM on the CPU: the figures the closure node group is built on.

    python benchmarks/bench_svm_nodes.py [--resolution 64] [--samples 4 36] [--rounds 3] [--chain 16]
    blender -b --python benchmarks/bench_svm_nodes.py -- [same options]

Method: benchmarks/render_cost.py (a plane filling an orthographic frame, one sun, process CPU time at two
sample counts, interleaved rounds, the minimum over them). Each variant is a Diffuse BSDF whose Color is the
end of a chain of ``--chain`` nodes of one kind: each node takes the previous one's output and a value that
varies over the plane (the UV, the unit normal, a scalar near 1), so none folds to a constant and no value
decays to 0 (a Diffuse closure of colour 0 would be skipped), and a Mix node towards grey ends the chain;
``per node`` is the variant's cost less that of the same material without the chain, over its length.
Image reads take the same UV each (independent reads, as the node group's tables), each followed by a Mix
node (Vector) that sums them, whose own cost is taken off. Ratios are against a default Principled BSDF in
the same rounds.
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402
import bpy_scene as bs  # noqa: E402
import render_cost as rc  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    rc.add_arguments(p)
    p.add_argument("--chain", type=int, default=16, help="nodes per chain")
    p.add_argument("--markdown")
    return p


def _image(name: str, size: int, seed: int):
    import bpy  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    img = bpy.data.images.new(name, size, size, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    img.alpha_mode = "CHANNEL_PACKED"
    img.pixels.foreach_set(np.random.default_rng(seed).uniform(0.2, 0.7, size * size * 4).astype(np.float32))
    img.pack()
    return img


def _op(kind: str, op: str):
    """A Vector Math (``kind`` "vector") or Math node of operation ``op``: the chain's value first, then the
    UV (the unit normal for a cross or dot product, which would otherwise decay or vanish) or the scalar x."""
    def step(nt, acc, uv, n, x):
        node = nt.nodes.new("ShaderNodeVectorMath" if kind == "vector" else "ShaderNodeMath")
        node.operation = op
        other = (n if op in ("CROSS_PRODUCT", "DOT_PRODUCT") else uv) if kind == "vector" else x
        nt.links.new(acc, node.inputs[0])
        nt.links.new(other, node.inputs[1])
        if op == "MULTIPLY_ADD":
            nt.links.new(other, node.inputs[2])
        return node.outputs["Value" if op == "DOT_PRODUCT" else 0]
    return step


def _mix(non_uniform: bool):
    def step(nt, acc, uv, n, x):
        node = nt.nodes.new("ShaderNodeMix")
        node.data_type = "VECTOR"
        if non_uniform:
            node.factor_mode = "NON_UNIFORM"
            nt.links.new(uv, node.inputs[1])
        else:
            nt.links.new(x, node.inputs[0])
        nt.links.new(acc, node.inputs[4])
        nt.links.new(uv, node.inputs[5])
        return node.outputs[1]
    return step


def _combine(nt, acc, uv, n, x):
    node = nt.nodes.new("ShaderNodeCombineXYZ")
    nt.links.new(acc, node.inputs[0])
    nt.links.new(x, node.inputs[1])
    nt.links.new(x, node.inputs[2])
    return node.outputs[0]


def _read(size: int, interpolation: str):
    def step(nt, acc, uv, n, x):
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = _image(f"bench {size} {interpolation} {len(nt.nodes)}", size, len(nt.nodes))
        node.interpolation = interpolation
        nt.links.new(uv, node.inputs["Vector"])
        return _mix(False)(nt, acc, node.outputs["Color"], n, x)
    return step


KINDS = {   # name -> (step, what one step holds besides the node named)
    "Vector Math Add": (_op("vector", "ADD"), None),
    "Vector Math Multiply Add": (_op("vector", "MULTIPLY_ADD"), None),
    "Vector Math Cross Product": (_op("vector", "CROSS_PRODUCT"), None),
    "Vector Math Dot Product": (_op("vector", "DOT_PRODUCT"), None),
    "Vector Math Normalize": (_op("vector", "NORMALIZE"), None),
    "Mix (Vector)": (_mix(False), None),
    "Mix (Vector, non-uniform)": (_mix(True), None),
    "Math Multiply": (_op("scalar", "MULTIPLY"), None),
    "Math Multiply Add": (_op("scalar", "MULTIPLY_ADD"), None),
    "Combine XYZ": (_combine, None),
    "Image, Linear, 19 px": (_read(19, "Linear"), "Mix (Vector)"),
    "Image, Closest, 64 px": (_read(64, "Closest"), "Mix (Vector)"),
    "Image, Closest, 512 px": (_read(512, "Closest"), "Mix (Vector)"),
}


def _material(scene, plane, name: str, step, chain: int):
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    coord = nt.nodes.new("ShaderNodeTexCoord")
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    uv, n = coord.outputs["UV"], geo.outputs["Normal"]
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    nt.links.new(uv, sep.inputs[0])
    x = nt.nodes.new("ShaderNodeMath")          # 1 + u / 100: a scalar near 1 that does not fold
    x.operation = "MULTIPLY_ADD"
    nt.links.new(sep.outputs[0], x.inputs[0])
    x.inputs[1].default_value = 0.01
    x.inputs[2].default_value = 1.0
    start = nt.nodes.new("ShaderNodeMix")       # (u, v, 1) / 2: never parallel to the normal
    start.data_type = "VECTOR"
    start.inputs[0].default_value = 0.5
    nt.links.new(uv, start.inputs[4])
    nt.links.new(n, start.inputs[5])
    acc = start.outputs[1]
    if step is not None:
        for _ in range(chain):
            acc = step(nt, acc, uv, n, x.outputs[0])
    end = nt.nodes.new("ShaderNodeMix")
    end.data_type = "VECTOR"
    end.inputs[0].default_value = 0.5
    nt.links.new(acc, end.inputs[4])
    end.inputs[5].default_value = (0.5, 0.5, 0.5)
    nt.links.new(end.outputs[1], diffuse.inputs["Color"])
    nt.links.new(diffuse.outputs[0], out.inputs["Surface"])
    obj = rc.plane_copy(scene, plane, name)
    obj.data.materials.append(mat)
    return rc.Variant(obj, False)


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    scene, plane, _ = bs.reset_scene(args.resolution)
    scene.render.threads = args.threads
    scene.cycles.shading_system = False
    bs.add_sun(scene, bs.direction(30.0, 20.0), strength=2.0, name="Sun")
    base = rc.plane_copy(scene, plane, "principled")
    rc.principled(base)
    variants = {"principled": rc.Variant(base, False),
                "diffuse": _material(scene, plane, "diffuse", None, args.chain)}
    for name, (step, _) in KINDS.items():
        variants[name] = _material(scene, plane, name, step, args.chain)
    c = rc.measure(scene, variants, tuple(args.samples), args.rounds)
    per = {name: (c[name].us - c["diffuse"].us) / args.chain * 1000.0 for name in KINDS}
    for name, (_, extra) in KINDS.items():
        if extra is not None:
            per[name] -= per[extra]
    p = c["principled"].us
    s1, s2 = args.samples
    lines = [f"SVM node cost per shading point (CPU ns), chains of {args.chain}, {args.resolution} x "
             f"{args.resolution} px, samples {s1} -> {s2}, {args.threads} threads; Principled BSDF {p:.3f} us, "
             f"Diffuse BSDF alone {c['diffuse'].us:.3f} us a camera sample",
             "", "| node | ns per node | x Principled per node | x Mix (Vector) |", "|---|---:|---:|---:|"]
    mix = per["Mix (Vector)"]
    for name in KINDS:
        lines.append(f"| {name} | {per[name]:.1f} | {per[name] / 1000.0 / p:.3f} | "
                     f"{per[name] / mix if mix > 0 else float('nan'):.1f} |")
    lines.append("")
    lines.append(rc.spread_note(c, args.rounds))
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
