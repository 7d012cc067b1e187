# SPDX-License-Identifier: GPL-3.0-or-later
"""Per-material settings of a Neural BTF material: ``material.nbtf`` (a PropertyGroup).

Source and asset (and a PCA fallback asset), preset, representation, lighting, modeled lights,
area-light samples, world directions, crop, mapping scale, status and training progress. The training fields are written
by timers.py from the trainer runner's state; the panel only reads them.
"""

from __future__ import annotations

import bpy

from . import material as material_mod
from . import presets, tile_mapping

REPRESENTATIONS = [
    ("NEURAL", "Neural OSL", "Decoder network in an OSL script node (Cycles, CPU; OptiX with limits)"),
    ("PCA", "PCA Fallback", "PCA reconstruction in shader nodes (Cycles SVM and GPU, EEVEE)"),
]
LIGHTING_MODES = [
    ("CLOSURE", "Closures",
     "Cycles lights the BTF like any material: every light, the world, bounce light, passes (lobe decoder, CPU)"),
    ("KEY_LIGHTS", "Exact Key Lights",
     "Exact response to each modeled light, evaluated in the shader, with traced shadows (CPU)"),
    ("KEY_CLOSURE", "Key Light Closure",
     "Exact for one key light through a diffuse closure; Cycles supplies its shadows (GPU capable)"),
]
TRAINING_STATES = [
    ("IDLE", "Idle", ""), ("RUNNING", "Running", ""), ("DONE", "Done", ""), ("FAILED", "Failed", ""),
    ("CANCELLED", "Cancelled", ""), ("HUNG", "Hung", ""),
]
STATUS_LEVELS = [("INFO", "Info", ""), ("WARNING", "Warning", ""), ("ERROR", "Error", "")]

MODE_ARGUMENT = {"CLOSURE": "closure", "KEY_LIGHTS": "key_lights", "KEY_CLOSURE": "key_closure"}
REPRESENTATION_ARGUMENT = {"NEURAL": "neural", "PCA": "pca"}


def _is_light(_self, obj) -> bool:
    return obj.type == "LIGHT"


def _representation_changed(self, _context) -> None:
    """A material built with both representations switches live (``nbtf_pca``), without a rebuild.

    A material holding one representation keeps it: the choice applies at the next build.
    """
    apply_representation(self.id_data, self.representation)


def _tile_size_changed(self, _context) -> None:
    """The live real-world size: the material's Mapping scales follow at once, without a rebuild."""
    if not tile_mapping.is_recording():
        tile_mapping.apply_tile_size(self.id_data, self.tile_size)


def apply_representation(material, representation: str) -> bool:
    """Set the material's Neural/PCA switch to ``representation``; False if it holds one representation only."""
    if material is None or material_mod.SWITCH_PROP not in material.keys() or material.node_tree is None \
            or material_mod.SWITCH_NODE not in material.node_tree.nodes:
        return False
    material_mod.set_representation(material, 1.0 if representation == "PCA" else 0.0)
    return True


def has_switch(material) -> bool:
    """Whether ``material`` was built with both representations (the live Neural/PCA switch)."""
    return material is not None and material_mod.SWITCH_PROP in material.keys()


class NBTF_MaterialSettings(bpy.types.PropertyGroup):
    # source and asset
    source_path: bpy.props.StringProperty(
        name="BTF Source", subtype="FILE_PATH", options={"PATH_SUPPORTS_BLEND_RELATIVE"},
        description="Measured BTF: UBO2014 .btf, UBO2003/ATRIUM .zip, MERL .binary or an image folder's btf.json")
    source_summary: bpy.props.StringProperty(name="Source", description="Size, sampling and memory of the source")
    source_width: bpy.props.IntProperty(name="Width", description="Texels per row of the source", min=0)
    source_height: bpy.props.IntProperty(name="Height", description="Texel rows of the source", min=0)
    asset_path: bpy.props.StringProperty(
        name="Neural BTF Asset", subtype="DIR_PATH", options={"PATH_SUPPORTS_BLEND_RELATIVE"},
        description="Trained asset folder NAME.nbtf (written by Train, or loaded)")
    asset_summary: bpy.props.StringProperty(name="Asset", description="Method, latents and size of the asset")
    asset_numbers: bpy.props.StringProperty(
        name="Asset Numbers", description="Stored size, compression against the source as float32 and the "
                                          "held-out error (PSNR) from the asset's manifest")
    fallback_asset_path: bpy.props.StringProperty(
        name="PCA Fallback Asset", subtype="DIR_PATH", options={"PATH_SUPPORTS_BLEND_RELATIVE"},
        description="A PCA asset NAME.nbtf of the same texels, built beside the neural asset as the GPU / EEVEE "
                    "fallback: the material then holds both and Representation switches between them live")
    fallback_asset_summary: bpy.props.StringProperty(name="Fallback",
                                                     description="Method, coefficients and size of the fallback")
    texel_size_mm: bpy.props.FloatProperty(
        name="Texel Size", description="Physical size of one texel, from the source or asset (0: unknown)",
        default=0.0, min=0.0, precision=4)

    # training
    preset: bpy.props.EnumProperty(
        name="Preset", description="Speed / accuracy trade of the training (numbers in each tooltip)",
        items=presets.enum_items(), default=presets.DEFAULT_PRESET)
    representation: bpy.props.EnumProperty(
        name="Representation", items=REPRESENTATIONS, default="NEURAL", update=_representation_changed,
        description="What the material evaluates: the neural decoder (OSL) or the PCA fallback (nodes). A material "
                    "built with a neural asset and a PCA fallback switches at once; otherwise it picks the asset "
                    "used at the next build (and the method Train fits)")
    use_crop: bpy.props.BoolProperty(name="Crop", description="Train on a rectangle of the source only")
    crop_x: bpy.props.IntProperty(name="X", description="Left texel of the crop", min=0, subtype="PIXEL")
    crop_y: bpy.props.IntProperty(name="Y", description="Top texel of the crop", min=0, subtype="PIXEL")
    crop_width: bpy.props.IntProperty(name="Width", description="Crop width in texels", min=1, default=64,
                                      subtype="PIXEL")
    crop_height: bpy.props.IntProperty(name="Height", description="Crop height in texels", min=1, default=64,
                                       subtype="PIXEL")
    seed: bpy.props.IntProperty(name="Seed", description="Random seed of the training (same seed, same result)",
                                default=0, min=0)
    train_fallback: bpy.props.BoolProperty(
        name="With PCA Fallback", default=True,
        description="Train the neural asset, then its PCA fallback of the same preset (seconds more): the material "
                    "then holds both, and Representation switches between them live")

    # material
    lighting_mode: bpy.props.EnumProperty(name="Lighting", items=LIGHTING_MODES, default="CLOSURE",
                                          description="How the material responds to the scene's lights")
    light_collection: bpy.props.PointerProperty(
        name="Lights", type=bpy.types.Collection,
        description="Collection whose lights are modeled (empty: every light of the scene)")
    exclude_whole_object: bpy.props.BoolProperty(
        name="Exclude Whole Object",
        description="Exact Key Lights on an object with other material slots: light linking excludes the whole "
                    "object from the modeled lights, so its other materials lose them too. Off: Build refuses")
    key_light: bpy.props.PointerProperty(
        name="Key Light", type=bpy.types.Object, poll=_is_light,
        description="The light modeled first, and the one of the Key Light Closure mode (empty: the brightest)")
    max_lights: bpy.props.IntProperty(name="Max Lights", description="At most this many lights are modeled",
                                      default=4, min=1, max=16)
    area_samples: bpy.props.IntProperty(
        name="Area Samples", default=2, min=1, max=4,
        description="Sample points per side of an area light (n x n points; more is smoother and slower)")
    world_directions: bpy.props.IntProperty(
        name="World Directions", default=0, min=0, max=64,
        description="The world modeled through K fixed directions (suns; computed at build time, rebuild after "
                    "changing the world); 0 = off. Key Lights mode only")
    mapping_scale: bpy.props.FloatProperty(
        name="Scale", default=1.0, min=1e-4, soft_max=100.0,
        description="Multiplier on the texture's physical size (texels x texel size) at the next build while Tile "
                    "Size is 0; 1 = as measured")
    tile_size: bpy.props.FloatProperty(
        name="Tile Size", default=0.0, min=0.0, soft_max=10.0, precision=4, unit="LENGTH", subtype="DISTANCE",
        update=_tile_size_changed,
        description="Real-world width of one repeat of the texture, in scene units: changes the material's mapping "
                    "at once (no rebuild). Set by Load Asset (texels x texel size) and Build; 0 = from the asset")

    # scene analysis (nbtf.analyze_scene, scene_operators.py)
    focus_path: bpy.props.StringProperty(
        name="Requirements", subtype="FILE_PATH", options={"PATH_SUPPORTS_BLEND_RELATIVE"},
        description="The requirements file NAME.focus.json Analyze Scene wrote for this material (docs/focus.md)")
    focus_summary: bpy.props.StringProperty(
        name="Scene Requirements", description="What the analyzed shot needs: texels used, view angles, level")
    focus_suggestion: bpy.props.StringProperty(
        name="Suggested Preset", description="The preset the analyzed shot's screen coverage needs")

    # status
    status: bpy.props.StringProperty(name="Status", description="What happened last")
    status_level: bpy.props.EnumProperty(name="Status Level", items=STATUS_LEVELS, default="INFO")
    training_state: bpy.props.EnumProperty(name="Training", items=TRAINING_STATES, default="IDLE")
    training_progress: bpy.props.FloatProperty(name="Progress", subtype="FACTOR", min=0.0, max=1.0)
    training_eta_s: bpy.props.FloatProperty(name="ETA", description="Estimated time left (-1: unknown)",
                                            default=-1.0, unit="TIME_ABSOLUTE")
    training_loss: bpy.props.FloatProperty(name="Loss", description="Last training loss (-1: none yet)",
                                           default=-1.0, precision=5)
    training_psnr_db: bpy.props.FloatProperty(
        name="PSNR", description="PSNR (dB, linear RGB) at the last check, on the validation split (-1: none yet)",
        default=-1.0, precision=1)
    training_message: bpy.props.StringProperty(name="Training Message")
    training_log: bpy.props.StringProperty(name="Trainer Output",
                                           description="The trainer's last lines of output (newline separated)")

    def set_status(self, text: str, level: str = "INFO") -> None:
        self.status = text
        self.status_level = level

    def crop(self) -> tuple[int, int, int, int] | None:
        return (self.crop_x, self.crop_y, self.crop_width, self.crop_height) if self.use_crop else None


COPIED_FIELDS = ("source_path", "source_summary", "source_width", "source_height", "asset_path", "asset_summary",
                 "asset_numbers", "fallback_asset_path", "fallback_asset_summary", "texel_size_mm", "preset",
                 "representation",
                 "use_crop", "crop_x", "crop_y", "crop_width", "crop_height", "seed", "train_fallback", "lighting_mode",
                 "light_collection", "key_light", "max_lights", "area_samples", "world_directions",
                 "exclude_whole_object",
                 "mapping_scale", "tile_size", "status", "status_level", "focus_path", "focus_summary",
                 "focus_suggestion")


def copy_settings(src, dst) -> None:
    """Copy the user-facing settings from one material's ``nbtf`` to another's (not the training state)."""
    for name in COPIED_FIELDS:
        setattr(dst, name, getattr(src, name))


def format_eta(seconds: float) -> str:
    if seconds < 0:
        return "ETA unknown"
    s = int(round(seconds))
    return f"ETA {s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"ETA {s // 60}:{s % 60:02d}"


CLASSES = (NBTF_MaterialSettings,)


def register_properties() -> None:
    bpy.types.Material.nbtf = bpy.props.PointerProperty(type=NBTF_MaterialSettings, name="Neural BTF")


def unregister_properties() -> None:
    if hasattr(bpy.types.Material, "nbtf"):
        del bpy.types.Material.nbtf
