"""Atomic writes of files and folders: the one implementation (pure standard library; Blender imports it).

    atomic_file(path, mode="wb", fsync=True)     # context manager: yields a temp file beside ``path``
    atomic_path(path, suffix="")                 # context manager: yields a temp *path* for a writer by name
    atomic_write_bytes(path, data) / atomic_write_text(path, text, encoding="utf-8")
    atomic_dir(path, overwrite=False)            # context manager: yields a temp folder beside ``path``
    tmp_prefix(path), old_prefix(path)           # ``.NAME.tmp-`` and ``.NAME.old-``
    recover_dir(path, is_complete, stale_s), remove_stale(path, stale_s)   # after a killed writer
    fsync_dir(path)

The guarantee, kill -9 included: under the final name there is either the old content or the new one,
never a half-written one. The data go to a temporary name in the *same* folder (so the final step is a
rename on one file system), are flushed and fsync'ed, and then ``os.replace`` puts them under the final
name in one step; the folder is fsync'ed after it so that the rename survives a power cut too. A writer
that fails (an exception, Ctrl-C) removes its temporary; one that is killed leaves it behind under a
recognisable name, ``.NAME.tmp-XXXX`` (a hidden file or folder, beside ``NAME``), which a later writer of
the same path removes once it is older than ``STALE_TMP_S`` (a writer still at work is left alone).

A folder cannot be swapped for another in one rename when the destination exists (``os.replace`` refuses
a non-empty folder), so ``atomic_dir`` with ``overwrite`` moves the old folder aside to ``.NAME.old-XXXX``
first and the new one in after it; a kill in between leaves no ``NAME`` but the complete old folder,
which :func:`recover_dir` (called by the next ``atomic_dir`` of that path) puts back. So a reader sees
the old folder or the new one, or, for that one moment, none; never a half-written one.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
import shutil
import tempfile
import time

STALE_TMP_S = 600.0  # a temporary this old belongs to a killed writer, not a running one


def tmp_prefix(path) -> str:
    """``.NAME.tmp-``: the prefix of every temporary written for ``path``."""
    return f".{pathlib.Path(path).name}.tmp-"


def old_prefix(path) -> str:
    """``.NAME.old-``: the prefix of a folder moved aside by an overwriting ``atomic_dir``."""
    return f".{pathlib.Path(path).name}.old-"


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def _parent(path: pathlib.Path) -> pathlib.Path:
    return path.parent if str(path.parent) else pathlib.Path(".")


def fsync_dir(path) -> None:
    """fsync a folder (its entries: a rename into it); a no-op where the system cannot (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def remove_stale(path, stale_s: float | None = None) -> None:
    """Remove the ``.NAME.tmp-*`` temporaries of ``path`` older than ``stale_s`` seconds (default
    ``STALE_TMP_S``): a killed writer's."""
    path = pathlib.Path(path)
    stale_s = STALE_TMP_S if stale_s is None else stale_s
    now = time.time()
    for p in _parent(path).glob(glob_escape(tmp_prefix(path)) + "*"):
        try:
            if now - p.lstat().st_mtime <= stale_s:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink()
        except OSError:
            pass


@contextlib.contextmanager
def _renamed_into_place(tmp, path, parent, fsync: bool):
    """The end of an atomic write: on a normal exit ``tmp`` is renamed to ``path`` (then ``parent`` fsync'ed);
    on an exception ``tmp`` is removed and ``path`` is untouched."""
    try:
        yield
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if fsync:
        fsync_dir(parent)


@contextlib.contextmanager
def atomic_file(path, mode: str = "wb", fsync: bool = True, encoding: str | None = None):
    """Write ``path`` atomically: yields an open temporary file ``.NAME.tmp-XXXX`` in the same folder;
    on a normal exit it is flushed, fsync'ed and renamed to ``path`` (replacing an existing file);
    on an exception it is removed and ``path`` is untouched. ``mode``: "wb" or "w" (text)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file mode must be 'w' or 'wb', got {mode!r}")
    path = pathlib.Path(path)
    parent = _parent(path)
    remove_stale(path)
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix(path), dir=parent)
    with _renamed_into_place(tmp, path, parent, fsync):
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600; the result is an ordinary file
        if mode == "w":
            f = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline="")
        else:
            f = os.fdopen(fd, "wb")
        with f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())


@contextlib.contextmanager
def atomic_path(path, suffix: str = "", fsync: bool = True):
    """Like :func:`atomic_file` for a writer that takes a file *name* (e.g. ``bpy.data.libraries.write``):
    yields the path of a fresh temporary ``.NAME.tmp-XXXX`` + ``suffix`` beside ``path``; on a normal exit
    it is fsync'ed and renamed to ``path``; on an exception it is removed and ``path`` is untouched."""
    path = pathlib.Path(path)
    parent = _parent(path)
    remove_stale(path)
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix(path), suffix=suffix, dir=parent)
    os.close(fd)
    with _renamed_into_place(tmp, path, parent, fsync):
        os.chmod(tmp, 0o666 & ~umask())
        yield pathlib.Path(tmp)
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def atomic_write_bytes(path, data: bytes, fsync: bool = True) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically (see the module's docstring); returns the path."""
    with atomic_file(path, "wb", fsync=fsync) as f:
        f.write(data)
    return pathlib.Path(path)


def atomic_write_text(path, text: str, encoding: str = "utf-8", fsync: bool = True) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically (see the module's docstring); returns the path."""
    return atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


def recover_dir(path, is_complete=None, stale_s: float | None = None) -> None:
    """Clean up after a killed ``atomic_dir`` of ``path``.

    A kill between moving the old folder aside and the new one in leaves ``.NAME.old-*`` and no ``NAME``:
    the newest old folder is put back when ``is_complete(folder)`` (default: always) says it is whole.
    Other ``.NAME.old-*`` folders and ``.NAME.tmp-*`` temporaries older than ``stale_s`` are removed.
    """
    path = pathlib.Path(path)
    parent = _parent(path)
    olds = sorted(parent.glob(glob_escape(old_prefix(path)) + "*"), key=lambda p: p.stat().st_mtime)
    if olds and not path.exists() and (is_complete is None or is_complete(olds[-1])):
        os.replace(olds.pop(), path)
    for p in olds:
        shutil.rmtree(p, ignore_errors=True)
    remove_stale(path, stale_s)


@contextlib.contextmanager
def atomic_dir(path, overwrite: bool = False, is_complete=None, fsync: bool = True):
    """Write the folder ``path`` atomically: yields a fresh temporary folder ``.NAME.tmp-XXXX`` beside it
    to fill; on a normal exit it is fsync'ed and renamed to ``path``; on an exception it is removed and
    ``path`` is untouched. An existing ``path`` is replaced only with ``overwrite`` (else FileExistsError):
    moved aside to ``.NAME.old-XXXX``, the new folder moved in, the old one removed; should the second
    rename fail, the old folder is put back. ``is_complete``: for :func:`recover_dir`. The caller checks
    that what it replaces is its own (e.g. an asset folder with a manifest) before entering."""
    dest = pathlib.Path(path)
    parent = _parent(dest)
    if not parent.is_dir():
        raise FileNotFoundError(f"{dest}: parent folder {parent} does not exist")
    recover_dir(dest, is_complete)
    if (dest.exists() or dest.is_symlink()) and not overwrite:
        raise FileExistsError(f"{dest}: already exists")
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=tmp_prefix(dest), dir=parent))
    old = None
    try:
        os.chmod(tmp, 0o777 & ~umask())   # mkdtemp makes 0700; the result is an ordinary folder
        yield tmp
        if fsync:
            for p in tmp.iterdir():   # the writers' files: flushed before the rename makes them visible
                if p.is_file() and not p.is_symlink():
                    with contextlib.suppress(OSError):
                        fd = os.open(p, os.O_RDONLY)
                        try:
                            os.fsync(fd)
                        finally:
                            os.close(fd)
            fsync_dir(tmp)
        if dest.exists() or dest.is_symlink():
            old = pathlib.Path(tempfile.mkdtemp(prefix=old_prefix(dest), dir=parent))
            os.rmdir(old)
            os.replace(dest, old)
        os.replace(tmp, dest)
        if fsync:
            fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and old.exists() and not dest.exists():
            os.replace(old, dest)  # put the previous folder back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
