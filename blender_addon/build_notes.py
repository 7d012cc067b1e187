# SPDX-License-Identifier: GPL-3.0-or-later
"""The one line Build Material adds to its status: what it changed in the scene, what renders the material
in the scene's engine, or what the artist must change so that it does not render black (bpy-free).

Which back end renders where (architecture.md, "Rendering model"):

* closure mode: Cycles with OSL where OSL runs (CPU, OptiX) renders the lobe decoder's closures; Cycles
  without OSL, a GPU without OptiX and EEVEE render the closure node group;
* exact key lights, neural: the OSL emission shader, only where OSL runs (elsewhere it is black);
* exact key lights, PCA: the PCA node group, everywhere; with both (the switch) the PCA side renders where
  OSL does not, once the switch shows it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SceneState:
    engine: str              # scene.render.engine
    osl: bool                # scene.cycles.shading_system
    osl_device_ok: bool      # material.osl_runs_on(scene): CPU, or GPU through OptiX


def build_note(mode: str, representation: str, before: SceneState, after: SceneState,
               shows_pca: bool = False) -> tuple[str, str]:
    """(text, level) for the status line; level "INFO" or "WARNING" (the material would render black)."""
    changed = "turned on Open Shading Language; " if after.osl and not before.osl and after.engine == "CYCLES" else ""
    cycles_osl = after.engine == "CYCLES" and after.osl and after.osl_device_ok
    if after.engine not in ("CYCLES",) and not after.engine.startswith("BLENDER_EEVEE"):
        return (f"the {after.engine} engine cannot render the BTF material: switch the render engine to Cycles "
                "or EEVEE", "WARNING")
    if mode == "closure":
        if cycles_osl:
            return changed + "Cycles OSL renders the lobe decoder's closures", "INFO"
        if after.engine == "CYCLES":
            why = "OSL is off" if not after.osl else "OSL does not run on this GPU (only CPU and OptiX)"
            return (f"{changed}Cycles renders the closure node group ({why}): diffuse ramps as Diffuse + Toon; "
                    "the lobe decoder itself needs OSL on the CPU", "INFO")
        return "EEVEE renders the closure node group; Cycles with OSL on the CPU renders the lobe decoder", "INFO"
    if representation == "pca" or (representation == "both" and shows_pca):
        return changed + "the PCA node group renders in Cycles and EEVEE", "INFO"
    if cycles_osl:
        return changed + "Cycles OSL renders the neural decoder", "INFO"
    fallback = ("or set Representation to PCA Fallback" if representation == "both" else
                "or use Lighting: Closures (renders everywhere)")
    if after.engine == "CYCLES" and not after.osl_device_ok:
        return (f"{changed}the Exact Key Lights shader is OSL and renders black on this GPU device: set Device to "
                f"CPU (or OptiX), {fallback}", "WARNING")
    if after.engine == "CYCLES":
        return (f"the Exact Key Lights shader is OSL and renders black with OSL off: turn on Open Shading "
                f"Language, {fallback}", "WARNING")
    return (f"EEVEE cannot run the Exact Key Lights OSL shader (it renders black): switch the render engine to "
            f"Cycles (CPU), {fallback}", "WARNING")
