"""``sdlmvs undistort WS``: COLMAP dense workspace WS/dense (undistorted PINHOLE images)."""
from __future__ import annotations

from pathlib import Path

ORDER = 20


def register(subparsers) -> None:
    from ..undistort import UndistortOptions

    p = subparsers.add_parser("undistort", help="WS/sparse -> COLMAP dense workspace WS/dense",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="workspace written by `sdlmvs sfm`")
    p.add_argument("--max-size", type=int, default=UndistortOptions().max_size,
                   help="long side of the undistorted images in pixels (-1: full size)")
    p.add_argument("--force", action="store_true", help="rebuild WS/dense even if it exists")
    p.set_defaults(func=run)


def run(args) -> int:
    import pycolmap

    if not args.debug:  # COLMAP's own per-image log lines; ours summarise them
        pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    from ..undistort import UndistortOptions, undistort

    undistort(args.ws, UndistortOptions(max_size=args.max_size, force=args.force))
    return 0
