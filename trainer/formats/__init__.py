"""Readers and writers of BTF sources, dispatched by signature and extension.

``open_btf(path)`` returns a ``Dataset``; ``write_btf(dataset, path, fmt)``
writes one. Every failure is a ``BTFFormatError`` naming the file.
"""

from __future__ import annotations

import os
import pathlib

from ..core.dataset import Dataset
from ..core.errors import BTFFormatError

WRITE_FORMATS = ("images", "dfmf", "bdi")
BONN_SIGNATURE_PREFIXES = (b"!DFMF", b"!FMF", b"!PVF", b"!BDIF")


def detect_format(path: str | os.PathLike) -> str:
    """One of 'images', 'bonn', 'archive', 'merl'; raises BTFFormatError if none fits."""
    p = pathlib.Path(path)
    if p.is_dir():
        if (p / "btf.json").is_file():
            return "images"
        raise BTFFormatError(p, "directory has no btf.json (image-folder BTF expected)")
    if not p.exists():
        raise BTFFormatError(p, "no such file or directory")
    if p.name == "btf.json":
        return "images"
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise BTFFormatError(p, f"cannot read: {exc.strerror or exc}") from None
    if not head:
        raise BTFFormatError(p, "file is empty (0 bytes)")
    if head.startswith(BONN_SIGNATURE_PREFIXES):
        return "bonn"
    if head.startswith(b"PK\x03\x04") or p.suffix.lower() == ".zip":
        return "archive"
    if p.suffix.lower() == ".binary":
        return "merl"
    if p.suffix.lower() == ".btf":
        raise BTFFormatError(p, f"unknown Bonn BTF signature {head[:10]!r}")
    raise BTFFormatError(p, "unrecognised BTF source (expected a Bonn .btf, a .zip archive, "
                            "a MERL .binary or an image folder with btf.json)")


def open_btf(path: str | os.PathLike, **options) -> Dataset:
    """Open any supported BTF source lazily.

    Options: ``orientation`` (Bonn files, see ``bonn.ORIENTATIONS``); for MERL
    ``height``, ``width`` and ``sampling``.
    """
    fmt = detect_format(path)
    if fmt == "images":
        from .images import read_image_folder
        return read_image_folder(path, **options)
    if fmt == "bonn":
        from .bonn import read_bonn
        return read_bonn(path, **options)
    if fmt == "archive":
        from .archive import read_zip_archive
        return read_zip_archive(path, **options)
    from .merl import read_merl
    return read_merl(path, **options)


def write_btf(dataset: Dataset, path: str | os.PathLike, fmt: str = "images", **options) -> pathlib.Path:
    """Write ``dataset`` as ``fmt`` ('images', 'dfmf' or 'bdi'); returns the written path."""
    if fmt == "images":
        from .images import write_image_folder
        return write_image_folder(dataset, path, **options)
    if fmt == "dfmf":
        from .bonn import write_dfmf
        return write_dfmf(dataset, path, **options)
    if fmt == "bdi":
        from .bonn import write_bdi
        return write_bdi(dataset, path, **options)
    raise BTFFormatError(path, f"unknown output format {fmt!r}; choose one of {', '.join(WRITE_FORMATS)}")
