# SPDX-License-Identifier: GPL-3.0-or-later
"""The node trees of the OSL materials: the neural key-light material (script node, latent images, drivers, the
optional PCA fallback and its switch) and the closure material (closure shader and closure node group).

``material.build_material`` validates everything, then calls :func:`build_neural` or :func:`build_closure_nodes`.
"""

from __future__ import annotations

import bpy

from ..osl import generator
from . import bpy_env, closure_nodes, pca_nodes
from .material_common import (
    BACKEND_NODE,
    MAPPING_NODE,
    SWITCH_NODE,
    SWITCH_PROP,
    add_driver,
    albedo_image_name,
    ambient_albedo,
    assign_slot,
    clear_switch,
    drive_light,
    ensure_image,
    fresh_material,
    image_names,
    light_kind,
    rgba,
    set_world_sun,
    text_name,
    update_light_linking,
)
from .world_capture import world_fingerprint


def switch_ui(mat) -> None:
    ui = mat.id_properties_ui(SWITCH_PROP)
    ui.update(min=0.0, max=1.0, soft_min=0.0, soft_max=1.0, step=100,
              description="BTF representation: 0 = Neural OSL (CPU), 1 = PCA fallback (GPU, EEVEE)")


def _latent_images(asset, created, image_dir) -> list:
    """The latent group images (RGBA, 4 latents each) of ``asset``."""
    k = asset.latents.shape[2]
    names = image_names(asset)
    return [ensure_image(names[g], rgba(asset.latents[..., 4 * g:4 * g + 4], 0.0), created, image_dir)
            for g in range((k + 3) // 4)]


def _shader_text(asset, source: str, created):
    text = bpy.data.texts.get(text_name(asset))
    if text is None:
        text = bpy.data.texts.new(text_name(asset))
        created.append(text)
    text.clear()
    text.write(source)
    return text


def _base_nodes(nt, uv_name: str, scale, rotation):
    """Output, UV Map -> Mapping (scale, rotation) and a UV Tangent node: (output, mapping, tangent)."""
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (900, 0)
    out.target = "ALL"
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_name
    uv.location = (-900, 0)
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.name = MAPPING_NODE
    mapping.vector_type = "POINT"
    mapping.inputs["Scale"].default_value = (scale[0], scale[1], 1.0)
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, float(rotation))
    mapping.location = (-700, 0)
    nt.links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    tangent = nt.nodes.new("ShaderNodeTangent")
    tangent.direction_type = "UV_MAP"
    tangent.uv_map = uv_name
    tangent.location = (-300, -600)
    return out, mapping, tangent


def _bitangent_node(nt, uv_name: str):
    """The signed UV bitangent: a tangent-space Normal Map of (0, 1, 0) is sign * (n x t), Cycles' own sign."""
    bitangent = nt.nodes.new("ShaderNodeNormalMap")
    bitangent.name = "NBTF Bitangent"
    bitangent.space = "TANGENT"
    bitangent.uv_map = uv_name
    bitangent.inputs["Color"].default_value = (0.5, 1.0, 0.5, 1.0)
    bitangent.location = (-300, -800)
    return bitangent


def _script_node(nt, text, name: str, label: str):
    script = nt.nodes.new("ShaderNodeScript")
    script.name = name
    script.label = label
    script.location = (300, 0)
    script.mode = "INTERNAL"
    script.script = text
    bpy_env.compile_script_node(script)
    return script


def _texture_node(nt, mapping, img, interpolation: str, y: float, name: str):
    node = nt.nodes.new("ShaderNodeTexImage")
    node.name = name
    node.image = img
    node.interpolation = interpolation
    node.extension = "REPEAT"
    node.location = (-400, y)
    nt.links.new(mapping.outputs["Vector"], node.inputs["Vector"])
    return node


def _link_latents(nt, script, nodes) -> None:
    for g, node in enumerate(nodes):
        nt.links.new(node.outputs["Color"], script.inputs[f"Latents{g}"])
        if f"Latents{g}Alpha" in script.inputs:
            nt.links.new(node.outputs["Alpha"], script.inputs[f"Latents{g}Alpha"])


def build_closure_nodes(asset, source, scale, uv_name, rotation, interpolation, created, image_dir):
    """The closure material: the OSL closure shader (if ``source``) and the closure node group, mixed by
    ``IsOSL x (1 - switch)``: the script's IsOSL output is 1 under OSL, and under SVM and EEVEE, which drop a
    script node's links, the Math node's own default 0 takes its place, so the node group renders."""

    mat, nt = fresh_material(asset, created)
    out, mapping, tangent = _base_nodes(nt, uv_name, scale, rotation)
    bitangent = _bitangent_node(nt, uv_name)
    group, eevee_group = closure_nodes.build_group(asset, interpolation, created, image_dir)
    gnode = closure_nodes.add_group_node(nt, group, mapping, tangent, bitangent, rotation)
    if eevee_group is not None:   # EEVEE mipmaps Linear reads: its own output, the atlases read Closest
        out.target = "CYCLES"
        enode = closure_nodes.add_group_node(nt, eevee_group, mapping, tangent, bitangent, rotation,
                                             location=(300, -800), eevee=True)
        eout = nt.nodes.new("ShaderNodeOutputMaterial")
        eout.name = "NBTF Output EEVEE"
        eout.target = "EEVEE"
        eout.location = (900, -300)
        nt.links.new(enode.outputs["BSDF"], eout.inputs["Surface"])

    switch = nt.nodes.new("ShaderNodeValue")
    switch.name = SWITCH_NODE
    switch.label = "Representation: 0 Neural OSL (where OSL runs), 1 node group"
    switch.location = (300, 400)   # set by set_representation (no driver: closure mode reads nothing live)
    neural = nt.nodes.new("ShaderNodeMath")
    neural.operation = "SUBTRACT"
    neural.inputs[0].default_value = 1.0
    neural.location = (450, 400)
    nt.links.new(switch.outputs[0], neural.inputs[1])
    backend = nt.nodes.new("ShaderNodeMath")
    backend.name = BACKEND_NODE
    backend.label = "OSL x neural (0 without OSL)"
    backend.operation = "MULTIPLY"
    backend.inputs[0].default_value = 0.0          # what SVM and EEVEE see: the script's link is dropped
    backend.location = (600, 300)
    nt.links.new(neural.outputs[0], backend.inputs[1])
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.name = "NBTF Mix"
    mix.location = (750, 0)
    nt.links.new(backend.outputs[0], mix.inputs["Fac"])
    nt.links.new(gnode.outputs["BSDF"], mix.inputs[1])
    nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
    if source is not None:
        latent_images = _latent_images(asset, created, image_dir)
        mean_img = ensure_image(image_names(asset)[-2], rgba(asset.whitening.mean), created, image_dir)
        text = _shader_text(asset, source, created)
        script = _script_node(nt, text, "NBTF Closures", f"Neural BTF {asset.name} (closures)")
        nodes = [_texture_node(nt, mapping, img, interpolation, 300 - 280 * g, f"NBTF Latents{g}")
                 for g, img in enumerate(latent_images)]
        _link_latents(nt, script, nodes)
        mean_node = _texture_node(nt, mapping, mean_img, interpolation, 300 - 280 * len(nodes), "NBTF StatsMean")
        nt.links.new(mean_node.outputs["Color"], script.inputs["StatsMean"])
        # unread by the shader (it reads the tangent attributes itself): the links make Cycles compute them
        nt.links.new(tangent.outputs["Tangent"], script.inputs["Tangent"])
        nt.links.new(bitangent.outputs["Normal"], script.inputs["Bitangent"])
        script.inputs["Rotation"].default_value = float(rotation)
        nt.links.new(script.outputs["IsOSL"], backend.inputs[0])
        nt.links.new(script.outputs["BSDF"], mix.inputs[2])
    return mat


def light_specs(lights, area_samples: int) -> list:
    out = []
    for lo in lights:
        kind = light_kind(lo)
        if kind == "area":
            out.append(generator.LightSpec("area", lo.name, shape=lo.data.shape.lower(), samples=area_samples))
        else:
            out.append(generator.LightSpec(kind, lo.name))
    return out


def build_neural(asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength, rotation,
                  interpolation, created, image_dir=None, pca=None, suns=(), area_samples=2,
                  slot: int = 0) -> bpy.types.Material:
    names = image_names(asset)
    latent_images = _latent_images(asset, created, image_dir)
    mean_img = ensure_image(names[-2], rgba(asset.whitening.mean), created, image_dir)
    std_img = ensure_image(names[-1], rgba(asset.whitening.std), created, image_dir)
    text = _shader_text(asset, source, created)
    mat, nt = fresh_material(asset, created)
    out, mapping, tangent = _base_nodes(nt, uv_name, scale, rotation)
    script = _script_node(nt, text, "NBTF Decoder", f"Neural BTF {asset.name}")
    nodes = [_texture_node(nt, mapping, img, interpolation, 300 - 280 * g, f"NBTF Latents{g}")
             for g, img in enumerate(latent_images)]
    _link_latents(nt, script, nodes)
    y = 300 - 280 * len(nodes)
    mean_node = _texture_node(nt, mapping, mean_img, interpolation, y, "NBTF StatsMean")
    std_node = _texture_node(nt, mapping, std_img, interpolation, y - 280, "NBTF StatsStd")
    nt.links.new(mean_node.outputs["Color"], script.inputs["StatsMean"])
    nt.links.new(std_node.outputs["Color"], script.inputs["StatsStd"])
    # unread by the shader (it reads the tangent attributes itself): the links make Cycles compute them
    nt.links.new(tangent.outputs["Tangent"], script.inputs["Tangent"])
    nt.links.new(_bitangent_node(nt, uv_name).outputs["Normal"], script.inputs["Bitangent"])
    script.inputs["Rotation"].default_value = float(rotation)
    if "AmbientStrength" in script.inputs:    # key_lights: the ambient diffuse of the texel's albedo
        script.inputs["AmbientStrength"].default_value = float(ambient_strength)
        albedo = ambient_albedo(asset, ambient_strength)
        if albedo is not None:
            img = ensure_image(albedo_image_name(asset), rgba(albedo), created, image_dir)
            node = _texture_node(nt, mapping, img, interpolation, y - 560, "NBTF Albedo")
            nt.links.new(node.outputs["Color"], script.inputs["Albedo"])
    if "Shadows" in script.inputs:
        script.inputs["Shadows"].default_value = bool(shadows)
    if "BumpMapCorrection" in script.inputs:   # Cycles' bump terminator softening: the material's own setting
        add_driver(script.inputs["BumpMapCorrection"], "default_value", -1,
                    [("v", mat, "MATERIAL", "cycles.use_bump_map_correction")], None)
    for i, lo in enumerate(lights):
        drive_light(script, i, lo)
    for j, (direction, color) in enumerate(suns):
        set_world_sun(script, len(lights) + j, direction, color)

    if pca is None:
        nt.links.new(script.outputs["BSDF"], out.inputs["Surface"])
        clear_switch(mat)
        mat["nbtf_representation"] = "neural"
    else:
        pca_asset, (grid, n) = pca
        group = pca_nodes.build_pca_group(pca_asset, lights, mode, scale, uv_name, rotation, grid, n, created,
                                          area_samples=area_samples, n_world=len(suns),
                                          albedo=ambient_albedo(pca_asset, ambient_strength)
                                          if mode == "key_lights" else None)
        gnode = pca_nodes.add_group_node(nt, group, lights, rotation, ambient_strength, location=(300, -500),
                                         uv_scale=scale)
        for j, (direction, color) in enumerate(suns):
            set_world_sun(gnode, len(lights) + j, direction, color)
        switch = nt.nodes.new("ShaderNodeValue")
        switch.name = SWITCH_NODE
        switch.label = "Representation: 0 Neural OSL, 1 PCA"
        switch.location = (300, 300)
        mix = nt.nodes.new("ShaderNodeMixShader")
        mix.name = "NBTF Mix"
        mix.location = (650, 0)
        nt.links.new(switch.outputs[0], mix.inputs["Fac"])
        nt.links.new(script.outputs["BSDF"], mix.inputs[1])
        nt.links.new(gnode.outputs["BSDF"], mix.inputs[2])
        nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
        value = float(mat.get(SWITCH_PROP, 0.0))
        mat[SWITCH_PROP] = value
        switch_ui(mat)
        switch.outputs[0].default_value = value
        add_driver(switch.outputs[0], "default_value", -1, [("v", mat, "MATERIAL", f'["{SWITCH_PROP}"]')], None)
        mat["nbtf_representation"] = "both"
        mat["nbtf_fallback_asset"] = pca_asset.name
        mat["nbtf_pca_grid"] = int(n)

    mat["nbtf_asset"] = asset.name
    mat["nbtf_mode"] = mode
    mat["nbtf_lights"] = [lo.name for lo in lights]
    mat["nbtf_world_directions"] = len(suns)
    mat["nbtf_world_fingerprint"] = world_fingerprint(scene.world) if suns else ""

    assign_slot(obj, mat, slot)
    update_light_linking(scene, obj, lights, mode, created)
    scene.cycles.shading_system = True  # script nodes need OSL; the device is left as it is
    return mat
