"""Atomic output: write to a temporary file beside the target, then rename over it.

A killed run therefore leaves either the old file or the new one, never half a file, and
"the output exists" is a valid resume test.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Iterator


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it to ``path`` on success.

    The temporary name keeps the target's suffix, so writers that dispatch on the extension
    (Open3D, rasterio, trimesh, cv2) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes the file 0600; outputs get the usual permissions instead.
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ".<stem>.<8 random chars from mkstemp>.tmp<suffix>", as atomic_path names them
_TEMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[^.]+)?$")


def sweep_temporaries(folder: str | os.PathLike) -> int:
    """Delete temporaries that a killed run's ``atomic_path`` left in ``folder`` (not recursive).

    Only call it where no other writer is active. Returns the number removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    removed = 0
    for f in folder.iterdir():
        if f.is_file() and _TEMP_NAME.match(f.name):
            f.unlink(missing_ok=True)
            removed += 1
    return removed


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def linked_tree(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """``dst``: a copy of the folder ``src`` (replacing any), hard-linked where the file system
    allows, symbolic links kept as links. Writers here replace files atomically (new inodes),
    so the copy keeps the old contents at no extra space."""
    import shutil

    def link(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst, symlinks=True, copy_function=link)
