"""Bench helper: start a reconstruct run from another run's SfM and undistortion."""
from __future__ import annotations

import shutil
from pathlib import Path

DENSE_STAGES = ("adapt", "densify", "fuse", "mesh", "dsm")


def copy_sparse_run(src: Path, dst: Path) -> None:
    """Copy the finished run ``src`` to ``dst`` without its dense products, so a rerun of
    ``reconstruct`` (same photos) resumes after undistort: same poses, new dense step."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True, ignore=shutil.ignore_patterns("stereo", "adapt", "fused.*", "mesh.*",
                                                                            "dsm*", "report.*"))
    for stage in DENSE_STAGES:
        (dst / ".sdlmvs" / f"{stage}.json").unlink(missing_ok=True)
