# SPDX-License-Identifier: GPL-3.0-or-later
"""The material library's files, apart from its .blend files: tags, the catalog file
(``blender_assets.cats.txt``), and the asset folders a library material carries zipped (``EMBED_PROPS``).

``library.py`` (the Asset Browser side: previews, save, append) uses these and re-exports them.
"""

from __future__ import annotations

import hashlib
import io
import pathlib
import re
import tempfile
import uuid
import zipfile

import bpy

from ..trainer.core.errors import NBTFError

LIBRARY_NAME = "Neural BTF"
ASSET_TAG = "Neural BTF"
CATALOG_FILE = "blender_assets.cats.txt"
EMBED_PROPS = {False: "nbtf_embedded_asset", True: "nbtf_embedded_fallback"}
MAX_EMBEDDED_BYTES = 4 << 30               # what an embedded asset may unpack to
MODE_TAGS = {"closure": "Closures", "key_lights": "Exact Key Lights", "key_closure": "Key Light Closure"}


class LibraryError(NBTFError):
    """The library folder or one of its files cannot be used."""


# -- tags and catalogs --------------------------------------------------------------------------
def parse_tags(text: str) -> list[str]:
    """Comma-separated tags, stripped, without empties or repeats."""
    out = []
    for tag in (text or "").split(","):
        tag = " ".join(tag.split())
        if tag and tag not in out:
            out.append(tag)
    return out


def material_tags(material, user_tags=()) -> list[str]:
    """The asset's tags: ``ASSET_TAG``, the lighting mode (e.g. "Closures"), then the artist's."""
    tags = [ASSET_TAG]
    mode = MODE_TAGS.get(str(material.get("nbtf_mode", "")))
    if mode:
        tags.append(mode)
    return tags + [t for t in user_tags if t not in tags]


def catalog_path(material, user_tags=(), catalog: str = "") -> str:
    """The catalog of the asset: ``catalog`` if given, else ``Neural BTF/<first tag of the artist's>``, else
    ``Neural BTF/<lighting mode>``. Components are cleaned (no ':', no empty parts)."""
    if not catalog:
        tags = list(user_tags) or [t for t in material_tags(material) if t != ASSET_TAG]
        catalog = f"{LIBRARY_NAME}/{tags[0]}" if tags else LIBRARY_NAME
    parts = [" ".join(part.replace(":", "-").replace("\\", "-").split()) for part in catalog.split("/")]
    parts = [part for part in parts if part]
    if not parts:
        raise LibraryError(f"catalog {catalog!r} has no name")
    return "/".join(parts)


_UUID = re.compile(r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$")


def read_catalogs(folder) -> tuple[list[str], dict[str, str]]:
    """(the file's lines, {catalog path: UUID}) of ``folder``'s catalog file; raises LibraryError on a bad one."""
    path = pathlib.Path(folder) / CATALOG_FILE
    if not path.exists():
        return ["# This is an Asset Catalog Definition file for Blender.", "#",
                "# Empty lines and lines starting with `#` will be ignored.",
                "# The first non-ignored line should be the version indicator.",
                '# Other lines are of the format "UUID:catalog/path/for/assets:simple catalog name"',
                "", "VERSION 1", ""], {}
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise LibraryError(f"{path}: cannot read the catalog file: {exc}") from None
    catalogs, version = {}, False
    for i, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        if not version:
            if not text.startswith("VERSION "):
                raise LibraryError(f"{path}: line {i}: expected 'VERSION 1' before the catalogs, got {text[:60]!r}")
            version = True
            continue
        fields = text.split(":", 2)
        if len(fields) < 2 or not _UUID.match(fields[0]) or not fields[1]:
            raise LibraryError(f"{path}: line {i} is not 'UUID:catalog/path:simple name': {text[:60]!r}")
        catalogs.setdefault(fields[1], fields[0])
    if not version:
        raise LibraryError(f"{path}: no 'VERSION 1' line: not a Blender asset catalog file")
    return lines, catalogs


def catalog_update(folder, cat_path: str) -> tuple[str, list[str] | None]:
    """(UUID of ``cat_path``, the catalog file's new lines or None if it already holds it)."""
    lines, catalogs = read_catalogs(folder)
    if cat_path in catalogs:
        return catalogs[cat_path], None
    cat_id = str(uuid.uuid4())
    parts = cat_path.split("/")
    new = list(lines)
    for depth in range(1, len(parts) + 1):   # the parents too, so the Asset Browser shows the tree
        sub = "/".join(parts[:depth])
        if sub not in catalogs:
            sub_id = cat_id if depth == len(parts) else str(uuid.uuid4())
            new.append(f"{sub_id}:{sub}:{sub.replace('/', '-')}")
            catalogs[sub] = sub_id
    return cat_id, new


# -- the embedded asset -------------------------------------------------------------------------
def _asset_dir(path: str) -> pathlib.Path:
    p = pathlib.Path(bpy.path.abspath(path))
    return p.parent if p.is_file() else p


def embed_assets(target, settings) -> list[str]:
    """Zip the settings' asset folder (and PCA fallback folder) into ``target``'s ``EMBED_PROPS``; return what
    was embedded. A folder that is gone is fine if ``target`` already carries its copy (a library material)."""
    from ..trainer.core.asset import asset_files  # noqa: PLC0415

    done = []
    for fallback, key in EMBED_PROPS.items():
        path = settings.fallback_asset_path if fallback else settings.asset_path
        if not path:
            target.pop(key, None)
            continue
        folder = _asset_dir(path)
        if not folder.is_dir():
            if key in target:
                continue
            raise LibraryError(f"{folder}: asset folder not found, and the material carries no copy of it: "
                               "load the asset again (Load Asset) before saving")
        buf = io.BytesIO()
        try:
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
                for f in asset_files(folder):
                    z.write(f, arcname=f.name)
        except OSError as exc:
            raise LibraryError(f"{folder}: cannot read the asset folder: {exc}") from None
        target.pop(key, None)   # Blender 5.0 keeps an existing bytes property's old length on assignment
        target[key] = buf.getvalue()
        done.append(str(folder))
    return done


_embedded_cache: dict[str, object] = {}


def embedded_asset(material, fallback: bool = False):
    """The asset (or PCA fallback) ``material`` carries (Save to Library embeds it), or None if it carries none.

    Raises LibraryError naming the material if the copy is not a readable asset."""
    from ..trainer.core.asset import read_asset  # noqa: PLC0415

    data = material.get(EMBED_PROPS[fallback]) if material is not None else None
    if data is None:
        return None
    if not isinstance(data, bytes):
        raise LibraryError(f"material {material.name!r}: {EMBED_PROPS[fallback]} is not an embedded asset")
    digest = hashlib.sha256(data).hexdigest()
    if digest in _embedded_cache:
        return _embedded_cache[digest]
    settings = getattr(material, "nbtf", None)
    path = (settings.fallback_asset_path if fallback else settings.asset_path) if settings is not None else ""
    stem = bpy.path.clean_name(_asset_dir(path).name) if path else "embedded.nbtf"
    where = f"material {material.name!r} (its embedded {'fallback ' if fallback else ''}asset)"
    with tempfile.TemporaryDirectory(prefix="nbtf_embedded_") as tmp:
        root = pathlib.Path(tmp) / (stem or "embedded.nbtf")
        root.mkdir()
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as z:
                total = 0
                for info in z.infolist():
                    name = info.filename
                    if not name or "/" in name or "\\" in name or name in (".", "..") or info.is_dir():
                        raise LibraryError(f"{where}: entry {name!r} is not a plain file name")
                    total += info.file_size
                    if total > MAX_EMBEDDED_BYTES:
                        raise LibraryError(f"{where}: unpacks to more than {MAX_EMBEDDED_BYTES >> 30} GiB")
                    (root / name).write_bytes(z.read(info))
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise LibraryError(f"{where}: not a readable zip of an asset folder: {exc}") from None
        try:
            asset = read_asset(root)
        except NBTFError as exc:
            raise LibraryError(f"{where}: {exc}") from None
    if len(_embedded_cache) >= 4:
        _embedded_cache.pop(next(iter(_embedded_cache)))
    _embedded_cache[digest] = asset
    return asset
