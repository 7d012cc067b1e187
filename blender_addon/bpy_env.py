# SPDX-License-Identifier: GPL-3.0-or-later
"""bpy environment helpers: the oslquery path fix, OSL on, CPU device, script-node compilation.

In the bpy module build (``pip install bpy``) ``import oslquery`` fails, and
Cycles' script-node compilation (``cycles.osl.update_script_node``) needs it.
The module lives in Blender's own ``python/lib/pythonX.Y/site-packages``;
:func:`ensure_oslquery` adds that folder to ``sys.path`` once (the only place
where the Python folder name is computed). Inside a full Blender the import
already works and nothing is changed.
"""

from __future__ import annotations

import contextlib
import functools
import glob
import os
import sys
import tempfile

import bpy

from ..trainer.core.errors import NBTFError


class OSLCompileError(NBTFError):
    """The generated OSL source did not compile; ``messages`` holds the compiler output."""

    def __init__(self, message: str, messages: str = ""):
        super().__init__(message + (f"\n{messages}" if messages else ""))
        self.messages = messages


@functools.lru_cache(maxsize=1)
def blender_site_packages() -> str | None:
    """Blender's bundled site-packages folder (holds oslquery, OpenImageIO), or None if absent."""
    lib = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib")
    name = f"python{sys.version_info.major}.{sys.version_info.minor}"
    candidate = os.path.join(lib, name, "site-packages")
    if os.path.isdir(candidate):
        return candidate
    found = sorted(glob.glob(os.path.join(lib, "python3*", "site-packages")))
    return found[-1] if found else None


@functools.lru_cache(maxsize=1)
def ensure_oslquery():
    """Import and return ``oslquery``, adding Blender's site-packages to sys.path where needed."""
    try:
        import oslquery  # noqa: PLC0415
        return oslquery
    except ImportError:
        pass
    path = blender_site_packages()
    if path and path not in sys.path:
        sys.path.append(path)
    try:
        import oslquery  # noqa: PLC0415
    except ImportError as exc:
        raise OSLCompileError(f"cannot import oslquery (looked in {path!r}): OSL script nodes cannot compile") from exc
    return oslquery


def osl_available() -> bool:
    return bool(getattr(bpy.app.build_options, "cycles_osl", False))


def enable_osl(scene: bpy.types.Scene, device: str = "CPU") -> None:
    """Cycles, OSL shading system, CPU device (OSL script nodes with trace() need the CPU)."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = device
    scene.cycles.shading_system = True


@contextlib.contextmanager
def _captured_output():
    """Capture process-level stdout and stderr (the OSL compiler prints its errors there)."""
    buf = tempfile.TemporaryFile(mode="w+b")
    saved = []
    try:
        for stream, fd in ((sys.stdout, 1), (sys.stderr, 2)):  # the C++ side writes to the raw fds
            try:
                stream.flush()
            except (AttributeError, OSError, ValueError):
                pass
            try:
                copy = os.dup(fd)
            except OSError:
                continue
            saved.append((stream, fd, copy))
            os.dup2(buf.fileno(), fd)
        yield buf
    finally:
        for stream, fd, copy in saved:
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
            os.dup2(copy, fd)
            os.close(copy)


def compile_osl_source(source: str) -> tuple[bool, str]:
    """Compile OSL ``source`` with Cycles' compiler: (ok, compiler messages). Needs a bpy with OSL."""
    import _cycles  # noqa: PLC0415 (only importable once bpy is)

    with tempfile.TemporaryDirectory(prefix="nbtf_osl_") as tmp:
        src = os.path.join(tmp, "shader.osl")
        dst = os.path.join(tmp, "shader.oso")
        with open(src, "w", encoding="utf-8") as f:
            f.write(source)
        with _captured_output() as buf:
            ok = bool(_cycles.osl_compile(src, dst))
        buf.seek(0)
        messages = buf.read().decode("utf-8", "replace")
        buf.close()
        ok = ok and os.path.exists(dst)
    return ok, messages


def compile_script_node(node) -> None:
    """Compile an Internal-mode script node (its text block) and create its sockets; raise on failure."""
    ensure_oslquery()
    from cycles import osl as cycles_osl  # noqa: PLC0415

    reports: list[str] = []

    def report(kind, message):
        reports.append(f"{'/'.join(sorted(kind))}: {message}")

    ok = cycles_osl.update_script_node(node, report)
    if not ok:
        raise OSLCompileError(f"OSL script node {node.name!r} failed to compile", "\n".join(reports))


def measurement_render(scene, resolution: tuple[int, int], film_transparent: bool) -> None:
    """Render settings that make a Cycles render a measurement: CPU, OSL on, direct light only, no denoiser and
    no adaptive sampling, a 0.01 px pixel filter (pixel centres), ``resolution`` (x, y) at 100 %, the Standard
    view transform with no look, exposure or gamma. render_cmp's scenes and the tests' scene share them."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.shading_system = True           # OSL
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0                  # direct light only: every method sees the same light
    scene.cycles.filter_width = 0.01              # pixel centres, like the AOV pass
    scene.cycles.use_adaptive_sampling = False
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = film_transparent
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def poll_requirements(cls, requirements) -> bool:
    """An operator's ``poll``: False, with the first unmet requirement's message set, else True.

    ``requirements``: (unmet, message) pairs, in order; a generator is read only up to the first unmet one, so a
    later requirement may assume the earlier ones hold."""
    for unmet, message in requirements:
        if unmet:
            cls.poll_message_set(message)
            return False
    return True
