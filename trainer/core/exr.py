"""The project's one OpenEXR helper: read and write named float channels.

Arrays are (H, W) per channel, row 0 = top of the image (the order EXR stores
scanlines in, ``INCREASING_Y``). Values are float32 on read whatever the
stored pixel type (HALF, FLOAT or UINT). Writing uses ZIP compression, float32
by default, float16 ("half") per channel on request. A multilayer EXR (Blender's
render passes: one part per pass, channels ``ViewLayer.uv.R``...) is read whole
with :func:`read_parts` / :func:`read_layers` and written with :func:`write_parts`.

Two backends, chosen once per process: the ``OpenEXR`` package (3.x, its
``OpenEXR.File`` API; what the trainer installs) and, where that is missing,
``OpenImageIO`` (what Blender ships: inside Blender the add-on reads and writes
assets through it). ``NBTF_EXR_BACKEND=openexr|oiio`` forces one. With neither
every call raises a ``BTFFormatError`` saying so. Every failure is a
``BTFFormatError`` naming the file.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import BTFFormatError

HALF_MAX = 65504.0
MAX_PIXELS = 1 << 28  # 16k x 16k: beyond any texture this project reads
# float16 has a 10-bit mantissa: relative rounding error at most 2**-11 for normal numbers.
HALF_REL_EPS = 2.0 ** -11
HALF_MIN_NORMAL = 2.0 ** -14


def _openexr(path):
    try:
        import OpenEXR  # noqa: PLC0415 (lazy: Blender may not ship it)
    except ImportError:
        raise BTFFormatError(path, "the OpenEXR Python package is not installed; "
                                   "install it (pip install OpenEXR) to read or write .exr files") from None
    return OpenEXR


def backend() -> str:
    """'openexr' or 'oiio' (OpenImageIO, bundled with Blender); 'none' when neither imports."""
    forced = os.environ.get("NBTF_EXR_BACKEND", "").strip().lower()
    if forced in ("openexr", "oiio"):
        return forced
    for name, module in (("openexr", "OpenEXR"), ("oiio", "OpenImageIO")):
        try:
            __import__(module)
            return name
        except ImportError:
            continue
    return "none"


def _oiio(path):
    try:
        import OpenImageIO  # noqa: PLC0415
    except ImportError:
        raise BTFFormatError(path, "neither the OpenEXR nor the OpenImageIO Python package is available; "
                                   "install OpenEXR (pip install OpenEXR) to read or write .exr files") from None
    return OpenImageIO


def _oiio_write(path, prepared: dict[str, np.ndarray]) -> None:
    oiio = _oiio(path)
    names = list(prepared)
    h, w = next(iter(prepared.values())).shape
    spec = oiio.ImageSpec(w, h, len(names), "float")
    spec.channelnames = tuple(names)
    spec.channelformats = tuple(oiio.TypeDesc("half" if prepared[n].dtype == np.float16 else "float")
                                for n in names)
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(os.fspath(path))
    if out is None or not out.open(os.fspath(path), spec):
        raise BTFFormatError(path, f"cannot write EXR: {oiio.geterror() or 'OpenImageIO refused the file'}")
    pixels = np.stack([prepared[n].astype(np.float32) for n in names], axis=-1)
    ok = out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
        raise BTFFormatError(path, f"cannot write EXR: {out.geterror() or oiio.geterror()}")


def _existing_file(path) -> str:
    """``path`` as a string; BTFFormatError where it is missing or not a file."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise BTFFormatError(path, "no such EXR file")
    if not os.path.isfile(p):
        raise BTFFormatError(path, "not a file")
    return p


def _oiio_read(path, header_only: bool):
    oiio = _oiio(path)
    p = _existing_file(path)
    inp = oiio.ImageInput.open(p)
    if inp is None:
        raise BTFFormatError(path, f"not a readable OpenEXR file (corrupt or truncated?): {oiio.geterror()}")
    try:
        spec = inp.spec()
        if header_only:
            return (spec.height, spec.width), None
        px = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if px is None:
            raise BTFFormatError(path, f"cannot read EXR pixels (corrupt or truncated?): {inp.geterror()}")
        px = np.asarray(px, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
        return (spec.height, spec.width), {n: px[:, :, i].copy() for i, n in enumerate(spec.channelnames)}
    finally:
        inp.close()


def _prepared(path, channels: dict[str, np.ndarray], half: bool | dict[str, bool]) -> dict[str, np.ndarray]:
    """``channels`` as contiguous float32 / float16 (H, W) arrays of one shape; BTFFormatError otherwise."""
    if not channels:
        raise BTFFormatError(path, "cannot write an EXR with no channels")
    shape = None
    prepared = {}
    for name, arr in channels.items():
        a = np.asarray(arr)
        if a.ndim != 2:
            raise BTFFormatError(path, f"channel {name!r}: expected a 2-D (H, W) array, got shape {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise BTFFormatError(path, f"channel {name!r}: shape {a.shape} differs from {shape}")
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise BTFFormatError(path, f"channel {name!r}: empty image {a.shape}")
        use_half = half.get(name, False) if isinstance(half, dict) else bool(half)
        with np.errstate(over="ignore", invalid="ignore"):
            prepared[name] = np.ascontiguousarray(a, dtype=np.float16 if use_half else np.float32)
    return prepared


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray], half: bool | dict[str, bool] = False) -> None:
    """Write ``channels`` (name -> (H, W) array, all the same shape) as a scanline EXR.

    ``half`` is one flag for all channels or a per-channel dict (missing names: float).
    Non-finite values are written as they are (EXR can hold them); callers that
    must not store them check first.
    """
    use_oiio = backend() == "oiio"
    OpenEXR = None if use_oiio else _openexr(path)
    prepared = _prepared(path, channels, half)
    if use_oiio:
        _oiio_write(path, prepared)
        return
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    try:
        f = OpenEXR.File(header, prepared)
        f.write(os.fspath(path))
    except (RuntimeError, ValueError, TypeError, OSError) as exc:
        raise BTFFormatError(path, f"cannot write EXR: {exc}") from None


def _open(path, header_only: bool):
    OpenEXR = _openexr(path)
    p = _existing_file(path)
    try:
        return OpenEXR.File(p, separate_channels=True, header_only=header_only)
    except (RuntimeError, ValueError, OSError) as exc:
        raise BTFFormatError(path, f"not a readable OpenEXR file (corrupt or truncated?): {exc}") from None


def exr_size(path: str | os.PathLike) -> tuple[int, int]:
    """(height, width) of an EXR from its header only (cheap)."""
    if backend() == "oiio":
        return _oiio_read(path, header_only=True)[0]
    f = _open(path, header_only=True)
    try:
        header = f.header()
    except (RuntimeError, ValueError, TypeError) as exc:
        raise BTFFormatError(path, f"EXR header cannot be read: {exc}") from None
    return _window_size(path, header)


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All channels of the first part: name -> float32 (H, W), row 0 = top."""
    _checked_size(path, *exr_size(path))  # header first: a corrupt data window must not turn into an allocation
    if backend() == "oiio":
        out = _oiio_read(path, header_only=False)[1]
        if not out:
            raise BTFFormatError(path, "EXR has no channels")
        return out
    f = _open(path, header_only=False)
    try:
        chans = f.channels()
        out = {}
        for name, ch in chans.items():
            px = np.asarray(ch.pixels)
            if px.ndim != 2:
                raise BTFFormatError(path, f"channel {name!r}: unexpected pixel array shape {px.shape}"
                                           " (subsampled or deep channels are not supported)")
            out[name] = px.astype(np.float32, copy=False)
    except BTFFormatError:
        raise
    except (RuntimeError, ValueError, TypeError, AttributeError) as exc:
        raise BTFFormatError(path, f"cannot read EXR pixels (corrupt or truncated?): {exc}") from None
    if not out:
        raise BTFFormatError(path, "EXR has no channels")
    return out


def _checked_size(path, h: int, w: int) -> None:
    if h < 1 or w < 1 or h * w > MAX_PIXELS:
        raise BTFFormatError(path, f"EXR header claims {w} x {h} pixels (at most {MAX_PIXELS:,}): corrupt header?")


def _window_size(path, header) -> tuple[int, int]:
    try:
        lo, hi = header["dataWindow"]
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise BTFFormatError(path, f"EXR header has no usable dataWindow: {exc}") from None
    return int(hi[1]) - int(lo[1]) + 1, int(hi[0]) - int(lo[0]) + 1


def _oiio_parts(path) -> list[dict[str, np.ndarray]]:
    oiio = _oiio(path)
    inp = oiio.ImageInput.open(_existing_file(path))
    if inp is None:
        raise BTFFormatError(path, f"not a readable OpenEXR file (corrupt or truncated?): {oiio.geterror()}")
    parts, index = [], 0
    try:
        while inp.seek_subimage(index, 0):
            spec = inp.spec()
            _checked_size(path, spec.height, spec.width)
            px = inp.read_image(index, 0, 0, spec.nchannels, "float")
            if px is None:
                raise BTFFormatError(path, f"cannot read EXR pixels (corrupt or truncated?): {inp.geterror()}")
            px = np.asarray(px, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
            parts.append({n: px[:, :, i].copy() for i, n in enumerate(spec.channelnames)})
            index += 1
    finally:
        inp.close()
    return parts


def read_parts(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every channel of every part (a multi-part EXR such as Blender's multilayer render: one part per pass):
    full channel name (``ViewLayer.uv.R``) -> float32 (H, W), row 0 = top. A name in two parts is an error."""
    if backend() == "oiio":
        parts = _oiio_parts(path)
    else:
        for part in _open(path, header_only=True).parts:   # sizes first: no allocation from a corrupt header
            _checked_size(path, *_window_size(path, part.header))
        try:
            parts = [{name: np.asarray(ch.pixels).astype(np.float32, copy=False) for name, ch in part.channels.items()}
                     for part in _open(path, header_only=False).parts]
        except (RuntimeError, ValueError, TypeError, AttributeError) as exc:
            raise BTFFormatError(path, f"cannot read EXR pixels (corrupt or truncated?): {exc}") from None
    out: dict[str, np.ndarray] = {}
    for chans in parts:
        for name, px in chans.items():
            if px.ndim != 2:
                raise BTFFormatError(path, f"channel {name!r}: unexpected pixel array shape {px.shape}"
                                           " (subsampled or deep channels are not supported)")
            if name in out:
                raise BTFFormatError(path, f"channel {name!r} is in two parts")
            out[name] = px
    if not out:
        raise BTFFormatError(path, "EXR has no channels")
    return out


def read_layers(path: str | os.PathLike, order: str = "RGBAXYZW") -> dict[str, np.ndarray]:
    """The layers of a multilayer EXR: layer name (a channel name up to its last dot: ``ViewLayer.uv``; ``""``
    for plain ``R``, ``G``...) -> float32 (H, W, C), its channels stacked in ``order`` (one letter per channel
    suffix); suffixes not in ``order`` are left out, and so is a layer left with none."""
    rank = {c: i for i, c in enumerate(order)}
    grouped: dict[str, dict[str, np.ndarray]] = {}
    for name, px in read_parts(path).items():
        layer, _, suffix = name.rpartition(".")
        if suffix in rank:
            grouped.setdefault(layer, {})[suffix] = px
    return {layer: np.stack([chans[c] for c in sorted(chans, key=rank.get)], axis=-1)
            for layer, chans in grouped.items()}


def write_parts(path: str | os.PathLike, parts: dict[str, dict[str, np.ndarray]]) -> None:
    """Write a multi-part EXR: part name -> its channels (name -> (H, W) float32 array, one shape per part),
    the layout Blender's multilayer render writes; :func:`read_parts` reads it back."""
    if not parts:
        raise BTFFormatError(path, "cannot write an EXR with no parts")
    prepared = {name: _prepared(path, chans, False) for name, chans in parts.items()}
    if backend() == "oiio":
        _oiio_write_parts(path, prepared)
        return
    OpenEXR = _openexr(path)
    try:
        f = OpenEXR.File([OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                                       chans, name=name) for name, chans in prepared.items()])
        f.write(os.fspath(path))
    except (RuntimeError, ValueError, TypeError, OSError) as exc:
        raise BTFFormatError(path, f"cannot write EXR: {exc}") from None


def _oiio_write_parts(path, prepared: dict[str, dict[str, np.ndarray]]) -> None:
    oiio = _oiio(path)
    specs = []
    for name, chans in prepared.items():
        h, w = next(iter(chans.values())).shape
        spec = oiio.ImageSpec(w, h, len(chans), "float")
        spec.channelnames = tuple(chans)
        spec.attribute("compression", "zip")
        spec.attribute("oiio:subimagename", name)
        specs.append(spec)
    out = oiio.ImageOutput.create(os.fspath(path))
    if out is None or not out.open(os.fspath(path), tuple(specs)):
        raise BTFFormatError(path, f"cannot write EXR: {oiio.geterror() or 'OpenImageIO refused the file'}")
    try:
        for i, chans in enumerate(prepared.values()):
            if i and not out.open(os.fspath(path), specs[i], "AppendSubimage"):
                raise BTFFormatError(path, f"cannot write EXR part {i}: {out.geterror()}")
            if not out.write_image(np.ascontiguousarray(np.stack(list(chans.values()), axis=-1))):
                raise BTFFormatError(path, f"cannot write EXR: {out.geterror() or oiio.geterror()}")
    finally:
        out.close()


def write_rgba(path: str | os.PathLike, array: np.ndarray, half: bool = False) -> None:
    """Write an (H, W, 3) RGB or (H, W, 4) RGBA image."""
    a = np.asarray(array)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise BTFFormatError(path, f"expected an (H, W, 3) or (H, W, 4) image, got shape {a.shape}")
    names = "RGBA"[: a.shape[2]]
    write_exr(path, {n: a[:, :, i] for i, n in enumerate(names)}, half=half)


def read_rgba(path: str | os.PathLike) -> np.ndarray:
    """Read an RGB(A) EXR as float32 (H, W, 3) or (H, W, 4) (4 when it has an A channel).

    A luminance-only image (channel ``Y``) is replicated to RGB. Channel names
    may carry one common layer prefix (``diffuse.R``...).
    """
    chans = read_exr(path)
    names = _find_rgba(chans)
    if names is None:
        raise BTFFormatError(path, f"EXR has no R, G, B channels (channels: {', '.join(sorted(chans))})")
    return np.stack([chans[n] for n in names], axis=-1)


def _find_rgba(chans: dict) -> list[str] | None:
    for prefix in [""] + sorted({k.rsplit(".", 1)[0] + "." for k in chans if "." in k}):
        if all(prefix + c in chans for c in "RGB"):
            names = [prefix + c for c in "RGB"]
            if prefix + "A" in chans:
                names.append(prefix + "A")
            return names
    if "Y" in chans:
        return ["Y", "Y", "Y"]
    return None


def half_roundtrip_ok(array: np.ndarray, rel_tol: float = 1e-3, abs_tol: float = 1e-6) -> bool:
    """Whether storing ``array`` as float16 keeps every value within tolerance.

    A value passes when ``|half(x) - x| <= abs_tol + rel_tol * |x|``. Values
    above 65504 in magnitude are out of half range and fail; so do non-finite
    values (they are not data). Tiny values lose precision as subnormals and
    pass only where ``abs_tol`` covers it.
    """
    a = np.asarray(array, dtype=np.float64)
    if a.size == 0:
        return True
    if not np.all(np.isfinite(a)):
        return False
    if np.max(np.abs(a)) > HALF_MAX:
        return False
    with np.errstate(over="ignore"):
        back = a.astype(np.float16).astype(np.float64)
    return bool(np.all(np.abs(back - a) <= abs_tol + rel_tol * np.abs(a)))
