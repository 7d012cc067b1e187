"""Fuzzing every BTF reader with seeded mutations of small valid files (fast subset; the full run is
benchmarks/bench_fuzz.py, which imports the corpus and the mutators from here).

Formats: Bonn DFMF (f32, model 0; f16, YUV model 11), FMF12 (height map), PVF, BDI (raw, bzip2, sparse),
the image folder (btf.json + EXR), the UBO2003-style zip archive (JPEG and RGBE .hdr members) and MERL
(header and size; the 35 MB body only by in-place patches).

Mutations: truncation, bit flips, byte insertion, deletion, huge 32-bit size fields written at random
offsets (0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 2^24...), zeroed and duplicated ranges, and for btf.json
value replacement with arbitrary JSON.

Per case the contract is: ``open_btf(path)`` and reading the data (the whole tensor when it is at most
16 MB, else the four corner texels and 64 random values) either succeed or raise ``BTFFormatError``;
nothing else may escape; each case ends within ``TIME_BOUND_S``; the tracemalloc peak stays below
``MEMORY_BOUND`` (MERL: ``MERL_MEMORY_FACTOR`` x its file size, as the reader holds the float64 table).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import struct
import time
import tracemalloc
import zipfile

import numpy as np
import pytest

from trainer.core.dataset import DenseDataset
from trainer.core.errors import AssetError, BTFFormatError
from trainer.core.sampling import AngularSampling
from trainer.formats import open_btf
from trainer.formats.bonn import write_bdi, write_dfmf

TIME_BOUND_S = 2.0
MEMORY_BOUND = 64 * 2 ** 20
MERL_MEMORY_FACTOR = 4.0
FULL_READ_BYTES = 16 * 2 ** 20
HUGE = (0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 0x01000000, 0xFFFFFFFE, 0x40000000, 0x00010000)
TEST_CASES_PER_FORMAT = 200

# Bugs this fuzzer found, now fixed; each has an exact reproducer at the end of this file. An escape the
# fuzz runs should tolerate goes here as (format prefix, exception type name, message part): none now.
KNOWN_BUGS: tuple[tuple[str, str, str], ...] = ()


# -- valid seeds -------------------------------------------------------------------------------------
def _dataset(h=3, w=4, nl=3, nv=2, seed=0):
    rng = np.random.default_rng(seed)
    s = AngularSampling.product(rng.uniform(0, 1.2, nl), rng.uniform(-3, 3, nl),
                                rng.uniform(0, 1.2, nv), rng.uniform(-3, 3, nv))
    return DenseDataset(rng.uniform(0.1, 1, (h, w, nl * nv, 3)).astype(np.float32), s)


# the hand-built Bonn bodies of the bad-input tests are the fuzzer's seeds too
from test_bonn_bad_input import _bdi  # noqa: E402
from test_bonn_bad_input import _fmf12 as fmf12_bytes  # noqa: E402
from test_bonn_bad_input import _pvf as pvf_bytes  # noqa: E402


def bdi_bytes(compression, nl=2, nv=2, w=2, h=3, mask=None) -> bytes:
    return _bdi(compression, nl, nv, w, h, mask, values=lambda n: np.linspace(0.1, 0.9, n))


def _jpeg(colour, size=(4, 3)) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def _hdr(w=4, h=3) -> bytes:
    px = np.full((h, w, 4), 128, np.uint8)
    px[..., 3] = 129
    return f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {h} +X {w}\n".encode() + px.tobytes()


def zip_bytes(kind: str = "jpg") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("UBO/readme.txt", b"hello")
        i = 0
        for tl, pl in ((0, 0), (30, 90)):
            for tv, pv in ((0, 0), (45, 180)):
                data = _jpeg((40 + tl, 50 + tv, 120)) if kind == "jpg" else _hdr()
                zf.writestr(f"UBO/MANYFILES/{i:05} tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.{kind}", data)
                i += 1
    return buf.getvalue()


def image_folder_files() -> dict[str, bytes]:
    """btf.json + two 3 x 2 EXR images, as {relative name: bytes}."""
    import tempfile

    from trainer.core import exr
    files = {}
    samples = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(2):
            p = pathlib.Path(tmp) / f"{i}.exr"
            exr.write_rgba(p, np.full((2, 3, 3), 0.25 + i, np.float32))
            files[f"{i}.exr"] = p.read_bytes()
            samples.append({"file": f"{i}.exr", "theta_l": 10.0 * i, "phi_l": 0.0, "theta_v": 0.0, "phi_v": 0.0})
    doc = {"format": "btf-images", "version": 1, "color_space": "linear", "cosine_included": False,
           "texel_size_mm": 0.5, "samples": samples}
    files["btf.json"] = json.dumps(doc).encode()
    return files


def bonn_seeds(tmp: pathlib.Path) -> dict[str, bytes]:
    ds = _dataset()
    return {"dfmf": write_dfmf(ds, tmp / "s_dfmf.btf", ncomp=3).read_bytes(),
            "dfmf11_f16": write_dfmf(ds, tmp / "s_dfmf11.btf", ncomp=2, color_model=11, scalar_size=2).read_bytes(),
            "fmf12": fmf12_bytes(), "pvf": pvf_bytes(),
            "bdi": write_bdi(ds, tmp / "s_bdi.btf", lines_per_chunk=2).read_bytes(),
            "bdi_bz2": bdi_bytes(1), "bdi_sparse": bdi_bytes(2, mask=[[1, 0], [0, 0], [1, 1]])}


FORMATS = ("dfmf", "dfmf11_f16", "fmf12", "pvf", "bdi", "bdi_bz2", "bdi_sparse", "images", "zip_jpg", "zip_hdr",
           "merl", "asset")


def asset_files() -> dict[str, bytes]:
    """A tiny neural asset folder (k = 5: two latent EXRs, whitening EXRs, decoder.npz, manifest.json)."""
    import tempfile

    from trainer.core.asset import Asset, write_asset
    from trainer.core.decoder import DecoderWeights
    from trainer.core.preprocess import Whitening
    from trainer.core.sampling import parse_spec
    rng = np.random.default_rng(9)
    k = 5
    ws = [rng.normal(0, 0.3, (8, k + 4)).astype(np.float32), rng.normal(0, 0.3, (3, 8)).astype(np.float32)]
    bs = [np.zeros(8, np.float32), np.zeros(3, np.float32)]
    a = Asset(name="fuzz", method="neural", height=3, width=2, sampling=parse_spec("grid:3,2"), cosine_included=True,
              texel_size_mm=0.5, whitening=Whitening(rng.normal(-2, 1, (3, 2, 3)).astype(np.float32),
                                                     rng.uniform(0.2, 1, (3, 2, 3)).astype(np.float32)),
              latents=rng.normal(0, 1, (3, 2, k)).astype(np.float32), decoder=DecoderWeights(k, ws, bs))
    with tempfile.TemporaryDirectory() as tmp:
        p = write_asset(a, pathlib.Path(tmp) / "fuzz.nbtf")
        return {f.name: f.read_bytes() for f in p.iterdir()}


# -- mutators --------------------------------------------------------------------------------------
def mutate_bytes(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    n = len(data)
    kind = ("truncate", "bitflip", "insert", "delete", "huge", "zero", "duplicate", "multi")[rng.integers(0, 8)]
    b = bytearray(data)
    if kind == "truncate":
        return kind, bytes(b[:rng.integers(0, n)])
    if kind == "bitflip":
        for _ in range(rng.integers(1, 9)):
            pos = rng.integers(0, n)
            b[pos] ^= 1 << int(rng.integers(0, 8))
        return kind, bytes(b)
    if kind == "insert":
        pos = int(rng.integers(0, n + 1))
        junk = rng.integers(0, 256, rng.integers(1, 17), dtype=np.uint8).tobytes()
        return kind, bytes(b[:pos]) + junk + bytes(b[pos:])
    if kind == "delete":
        pos = int(rng.integers(0, n))
        return kind, bytes(b[:pos]) + bytes(b[pos + int(rng.integers(1, 17)):])
    if kind == "huge":
        pos = int(rng.integers(0, max(n - 3, 1)))
        value = HUGE[rng.integers(0, len(HUGE))] if rng.random() < 0.7 else int(rng.integers(0, 2 ** 32))
        b[pos:pos + 4] = struct.pack("<I", value)
        return kind, bytes(b[:n]) if rng.random() < 0.9 else bytes(b[:n]) + bytes(int(rng.integers(1, 64)))
    if kind == "zero":
        pos = int(rng.integers(0, n))
        ln = int(rng.integers(1, 33))
        b[pos:pos + ln] = bytes(len(b[pos:pos + ln]))
        return kind, bytes(b)
    if kind == "duplicate":
        pos = int(rng.integers(0, n))
        ln = int(rng.integers(1, 65))
        return kind, bytes(b[:pos + ln]) + bytes(b[pos:])
    for _ in range(rng.integers(2, 5)):  # multi: several of the above
        _, data = mutate_bytes(data, rng)
        if not data:
            break
    return kind, data


JSON_VALUES = (None, True, False, 0, -1, 1, 2, 1e308, -1e308, 89.999, 90.0, 1e-300, "", "x", "../x", "/etc/passwd",
               "0.exr", [], {}, [1, 2], {"a": 1}, "btf-images", "linear", "srgb", 2 ** 63, "a" * 300)


def mutate_json_value(text: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    doc = json.loads(text)
    paths = []

    def walk(d, prefix):
        if isinstance(d, dict):
            for k, v in d.items():
                paths.append(prefix + (k,))
                walk(v, prefix + (k,))
        elif isinstance(d, list):
            for i, v in enumerate(d):
                paths.append(prefix + (i,))
                walk(v, prefix + (i,))
    walk(doc, ())
    path = paths[rng.integers(0, len(paths))]
    target = doc
    for key in path[:-1]:
        target = target[key]
    action = rng.random()
    if action < 0.15 and isinstance(target, dict):
        del target[path[-1]]
    elif action < 0.25 and isinstance(target, list):
        target.append(target[path[-1]])
    else:
        target[path[-1]] = JSON_VALUES[rng.integers(0, len(JSON_VALUES))]
    return "json_value", json.dumps(doc).encode()


# -- one case --------------------------------------------------------------------------------------
class NonFiniteValues(Exception):
    """A reader returned NaN or Inf instead of raising BTFFormatError (readers promise finite data)."""


def exercise(path) -> None:
    """Open and read: the whole tensor if small, else corner texels and random values. An asset folder
    (``*.nbtf``): read_asset, then reconstruct a few values (finite, >= 0)."""
    if str(path).endswith(".nbtf"):
        from trainer.core.asset import read_asset
        from trainer.core.reconstruct import reconstruct
        a = read_asset(path)
        rng = np.random.default_rng(0)
        d = rng.normal(0, 1, (8, 3))
        d[:, 2] = np.abs(d[:, 2])
        x = reconstruct(a, rng.integers(0, a.height, 8), rng.integers(0, a.width, 8), d, d[::-1])
        assert np.all(np.isfinite(x)) and np.all(x >= 0), "reconstruct of a readable asset is not finite"
        return
    ds = open_btf(path)
    if ds.nbytes_expanded <= FULL_READ_BYTES:
        a = ds.to_array()
        assert a.shape == ds.shape
        if not np.all(np.isfinite(a)):
            # Readers are lazy and may pass stored NaN/Inf on (BDI half floats, overflowing factor products);
            # the pipeline's contract is that prepare() refuses them with a BTFFormatError (or --sanitize).
            from trainer.fitting.prepare import prepare
            try:
                prepare(ds, np.arange(ds.n_configs))
            except BTFFormatError:
                raise NonFiniteValues("non-finite values read; prepare() refused them") from None
            raise AssertionError("non-finite values read and prepare() accepted them")
        return
    for y, x in ((0, 0), (0, ds.width - 1), (ds.height - 1, 0), (ds.height - 1, ds.width - 1)):
        ds.block(y, x, 1, 1, configs=[0, ds.n_configs - 1])
    rng = np.random.default_rng(0)
    ds.values(rng.integers(0, ds.n_texels, 64), rng.integers(0, ds.n_configs, 64))


def run_case(path) -> tuple[str, float, int, str]:
    """(outcome: 'ok' | 'BTFFormatError' | other exception type name, seconds, tracemalloc peak, message)."""
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    msg = ""
    try:
        exercise(path)
        outcome = "ok"
    except BTFFormatError as exc:
        outcome = "BTFFormatError"
        msg = str(exc)
    except NonFiniteValues as exc:
        outcome = "nonfinite->prepare:BTFFormatError"
        msg = str(exc)
    except AssetError as exc:
        outcome = "AssetError"
        msg = str(exc)
    except Exception as exc:  # noqa: BLE001 (the point: report anything else)
        outcome = type(exc).__name__
        msg = f"{exc!r}"[:300]
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    return outcome, dt, peak, msg


def classify(fmt: str, outcome: str, msg: str) -> str:
    for prefix, typ, text in KNOWN_BUGS:
        if fmt.startswith(prefix) and outcome == typ and text in msg:
            return f"known:{typ}"
    return outcome


class Fuzzer:
    """Seeded cases of one format inside ``workdir``; ``case(i)`` writes the mutated input, returns its path."""

    def __init__(self, fmt: str, workdir: pathlib.Path, seed: int = 0):
        self.fmt = fmt
        self.dir = pathlib.Path(workdir) / fmt
        self.dir.mkdir(parents=True, exist_ok=True)
        self.rng = np.random.default_rng([seed, FORMATS.index(fmt)])
        self.memory_bound = MEMORY_BOUND
        if fmt in ("dfmf", "dfmf11_f16", "fmf12", "pvf", "bdi", "bdi_bz2", "bdi_sparse"):
            self.seed = bonn_seeds(self.dir)[fmt]
        elif fmt.startswith("zip"):
            self.seed = zip_bytes(fmt.split("_")[1])
        elif fmt == "images":
            self.files = image_folder_files()
        elif fmt == "merl":
            self._merl_setup()
        elif fmt == "asset":
            self.files = asset_files()
        else:
            raise ValueError(fmt)

    # merl: a full-size valid file patched in place (and restored), plus a size-only file
    def _merl_setup(self):
        from trainer.formats import merl
        self.merl_size = merl.FILE_SIZE
        self.merl_valid = self.dir / "valid.binary"
        if not self.merl_valid.exists() or self.merl_valid.stat().st_size != merl.FILE_SIZE:
            with open(self.merl_valid, "wb") as f:
                f.write(np.array(merl.DIMS, dtype="<i4").tobytes())
                table = np.linspace(0.0, 1.0, 3 * merl.N_BINS).astype("<f8")
                table[::97] = -1.0   # unmeasured bins
                f.write(table.tobytes())
        self.merl_header = self.merl_valid.read_bytes()[:12]
        self.memory_bound = int(MERL_MEMORY_FACTOR * merl.FILE_SIZE)
        self._restore = None

    def _empty_folder(self, name: str) -> pathlib.Path:
        """``self.dir / name``, emptied (a fresh folder for a case's files)."""
        folder = self.dir / name
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir()
        return folder

    def restore(self) -> None:
        if self.fmt == "merl" and self._restore is not None:
            pos, original = self._restore
            with open(self.merl_valid, "r+b") as f:
                f.seek(pos)
                f.write(original)
            self._restore = None

    def case(self, i: int) -> tuple[str, pathlib.Path]:
        self.restore()
        rng = self.rng
        if self.fmt == "merl":
            return self._merl_case(rng)
        if self.fmt == "asset":
            folder = self._empty_folder("case.nbtf")
            files = dict(self.files)
            name = sorted(files)[int(rng.integers(0, len(files)))]
            if name == "manifest.json" and rng.random() < 0.6:
                kind, files[name] = mutate_json_value(files[name], rng)
            else:
                kind, files[name] = mutate_bytes(files[name], rng)
                kind = f"{name.split('.')[-1]}_{kind}"
            for n, data in files.items():
                (folder / n).write_bytes(data)
            return kind, folder
        if self.fmt == "images":
            folder = self._empty_folder("folder")
            files = dict(self.files)
            r = rng.random()
            if r < 0.35:
                kind, files["btf.json"] = mutate_json_value(files["btf.json"], rng)
            elif r < 0.6:
                kind, files["btf.json"] = mutate_bytes(files["btf.json"], rng)
            else:
                name = f"{int(rng.integers(0, 2))}.exr"
                kind, files[name] = mutate_bytes(files[name], rng)
                kind = "exr_" + kind
            for name, data in files.items():
                (folder / name).write_bytes(data)
            return kind, folder
        kind, data = mutate_bytes(self.seed, rng)
        path = self.dir / ("case.zip" if self.fmt.startswith("zip") else "case.btf")
        path.write_bytes(data)
        return kind, path

    def _merl_case(self, rng) -> tuple[str, pathlib.Path]:
        r = rng.random()
        if r < 0.55:   # header: bit flips / huge values in the 12-byte dims
            head = bytearray(self.merl_header)
            if rng.random() < 0.5:
                for _ in range(rng.integers(1, 4)):
                    head[rng.integers(0, 12)] ^= 1 << int(rng.integers(0, 8))
                kind = "header_bitflip"
            else:
                pos = int(rng.integers(0, 9))
                head[pos:pos + 4] = struct.pack("<I", HUGE[rng.integers(0, len(HUGE))])
                kind = "header_huge"
            self._patch(0, bytes(head))
            return kind, self.merl_valid
        if r < 0.9:    # size: a sparse file of the right header and a wrong (or right) size
            path = self.dir / "sized.binary"
            choices = [0, 1, 11, 12, 13, self.merl_size - 1, self.merl_size + 1, self.merl_size - 8,
                       self.merl_size + 8, 2 * self.merl_size, int(rng.integers(0, 2 * self.merl_size))]
            size = int(choices[rng.integers(0, len(choices))])
            with open(path, "wb") as f:
                f.write(self.merl_header[:min(12, size)])
            os.truncate(path, size)
            return "size", path
        # body: a NaN, an Inf or random bytes somewhere in the table (read fully)
        pos = 12 + 8 * int(rng.integers(0, (self.merl_size - 12) // 8))
        value = (np.array([np.nan, np.inf, -np.inf, 1e308, -5.0])[rng.integers(0, 5)]).astype("<f8").tobytes()
        self._patch(pos, value if rng.random() < 0.7 else rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
        return "body", self.merl_valid

    def _patch(self, pos: int, data: bytes) -> None:
        with open(self.merl_valid, "r+b") as f:
            f.seek(pos)
            self._restore = (pos, f.read(len(data)))
            f.seek(pos)
            f.write(data)


def fuzz_format(fmt: str, n: int, workdir, seed: int = 0, on_case=None) -> dict:
    """Run ``n`` cases; returns counts by outcome, max time, max peak, and the first failures."""
    fz = Fuzzer(fmt, pathlib.Path(workdir), seed)
    counts: dict[str, int] = {}
    failures = []
    max_t = max_mem = 0.0
    started = not tracemalloc.is_tracing()
    if started:
        tracemalloc.start()
    try:
        for i in range(n):
            kind, path = fz.case(i)
            outcome, dt, peak, msg = run_case(path)
            outcome = classify(fmt, outcome, msg)
            counts[outcome] = counts.get(outcome, 0) + 1
            max_t, max_mem = max(max_t, dt), max(max_mem, peak)
            allowed = ("ok", "AssetError") if fmt == "asset" else ("ok", "BTFFormatError",
                                                                   "nonfinite->prepare:BTFFormatError")
            bad = (outcome not in allowed
                   and not outcome.startswith("known:")) or dt > TIME_BOUND_S or peak > fz.memory_bound
            if bad and len(failures) < 20:
                kept = pathlib.Path(workdir) / f"failure_{fmt}_{i}{pathlib.Path(path).suffix}"
                if pathlib.Path(path).is_dir():
                    shutil.copytree(path, kept, dirs_exist_ok=True)
                elif pathlib.Path(path).stat().st_size < 2 ** 20:
                    shutil.copy(path, kept)
                failures.append({"case": i, "kind": kind, "outcome": outcome, "seconds": dt, "peak": peak,
                                 "message": msg, "kept": str(kept)})
            if on_case is not None:
                on_case(i, kind, outcome, dt, peak)
    finally:
        fz.restore()
        if started:
            tracemalloc.stop()
    return {"format": fmt, "cases": n, "counts": counts, "max_seconds": max_t, "max_peak_bytes": int(max_mem),
            "memory_bound": fz.memory_bound, "failures": failures}


# -- the tests -------------------------------------------------------------------------------------
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")   # overflow in exp of mutated factors


def test_seeds_are_valid(tmp_path):
    """The unmutated seeds read back (otherwise the fuzzing would only test the first check)."""
    for name, data in bonn_seeds(tmp_path).items():
        p = tmp_path / f"{name}.btf"
        p.write_bytes(data)
        assert open_btf(p).to_array().shape[-1] == 3, name
    for kind in ("jpg", "hdr"):
        p = tmp_path / f"a_{kind}.zip"
        p.write_bytes(zip_bytes(kind))
        assert open_btf(p).to_array().shape == (3, 4, 4, 3)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for name, data in image_folder_files().items():
        (folder / name).write_bytes(data)
    assert open_btf(folder).to_array().shape == (2, 3, 2, 3)


@pytest.mark.parametrize("fmt", [f for f in FORMATS if f != "merl"])
def test_fuzz_subset(tmp_path, fmt):
    res = fuzz_format(fmt, TEST_CASES_PER_FORMAT, tmp_path, seed=1)
    assert not res["failures"], json.dumps(res["failures"][:5], indent=1)
    errors = res["counts"].get("BTFFormatError", 0) + res["counts"].get("AssetError", 0)
    assert errors > TEST_CASES_PER_FORMAT // 4   # the mutations do hit checks


def test_fuzz_subset_merl(tmp_path):
    res = fuzz_format("merl", 60, tmp_path, seed=1)
    assert not res["failures"], json.dumps(res["failures"][:5], indent=1)
    assert res["counts"].get("ok", 0) >= 1 and res["counts"].get("BTFFormatError", 0) > 20


# -- the bugs the fuzzer found, fixed (exact reproducers) -------------------------------------------------
def _zip_with_empty_member_name() -> bytes:
    import zlib
    data = b"x"
    crc = zlib.crc32(data)
    local = struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, 0, 0, 0, crc, 1, 1, 0, 0) + data
    cd = struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, 0, 0, 0, crc, 1, 1, 0, 0, 0, 0, 0, 0, 0)
    eocd = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, 1, 1, len(cd), len(local), 0)
    return local + cd + eocd


def test_zip_with_empty_member_name_is_a_format_error(tmp_path):
    p = tmp_path / "empty_name.zip"
    p.write_bytes(_zip_with_empty_member_name())
    with pytest.raises(BTFFormatError):
        open_btf(p)


def test_zip_with_unsupported_version_is_a_format_error(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("a tl000 pl000 tv000 pv000.jpg", b"x")
    data = bytearray(buf.getvalue())
    data[data.find(b"PK\x01\x02") + 6] = 148
    p = tmp_path / "version.zip"
    p.write_bytes(bytes(data))
    with pytest.raises(BTFFormatError):
        open_btf(p)


def test_zip_claimed_size_does_not_allocate_256_mb(tmp_path):
    data = bytearray(zip_bytes("jpg"))
    i = data.find(b"PK\x01\x02")
    while i >= 0:
        struct.pack_into("<I", data, i + 20, 0x7FFFFFFF)     # compress_size in the central directory
        i = data.find(b"PK\x01\x02", i + 4)
    p = tmp_path / "claims.zip"
    p.write_bytes(bytes(data))
    outcome, _, peak, msg = run_case(p) if tracemalloc.is_tracing() else _traced(p)
    assert outcome in ("ok", "BTFFormatError"), msg
    assert peak < MEMORY_BOUND, f"{peak / 2 ** 20:.0f} MB for a {len(data)} byte file"


def _traced(p):
    tracemalloc.start()
    try:
        return run_case(p)
    finally:
        tracemalloc.stop()


def _asset_with(folder: pathlib.Path, files: dict, name: str, data) -> pathlib.Path:
    """The asset ``files`` written into the new ``folder``, the file ``name`` replaced by ``data``."""
    folder.mkdir()
    for n, content in files.items():
        (folder / n).write_bytes(bytes(data) if n == name else content)
    return folder


def test_corrupt_npz_stream_is_an_asset_error(tmp_path):
    from trainer.core.asset import read_asset
    files = asset_files()
    data = bytearray(files["decoder.npz"])
    name_len, extra_len = struct.unpack_from("<HH", data, 26)
    start = 30 + name_len + extra_len            # the first member's deflate stream
    data[start:start + 4] = b"\xff\xff\xff\xff"
    folder = _asset_with(tmp_path / "corrupt.nbtf", files, "decoder.npz", data)
    with pytest.raises(AssetError):
        read_asset(folder)


def test_exr_header_size_is_checked_before_pixels(tmp_path):
    files = asset_files()
    data = bytearray(files["stats_mean.exr"])
    key = b"dataWindow\x00box2i\x00"
    off = data.find(key) + len(key) + 4
    struct.pack_into("<4i", data, off, 0, 0, 4095, 4095)
    folder = _asset_with(tmp_path / "window.nbtf", files, "stats_mean.exr", data)
    outcome, _, peak, msg = _traced(folder)
    assert outcome == "AssetError", msg
    assert peak < MEMORY_BOUND, f"{peak / 2 ** 20:.0f} MB for a {len(data)} byte EXR"


def test_npz_unknown_compression_method_is_an_asset_error(tmp_path):
    from trainer.core.asset import read_asset
    files = asset_files()
    data = bytearray(files["decoder.npz"])
    struct.pack_into("<H", data, 8, 99)                       # first local header: compression method
    i = data.find(b"PK\x01\x02")
    while i >= 0:
        struct.pack_into("<H", data, i + 10, 99)              # every central directory entry
        i = data.find(b"PK\x01\x02", i + 4)
    folder = _asset_with(tmp_path / "method.nbtf", files, "decoder.npz", data)
    with pytest.raises(AssetError):
        read_asset(folder)
