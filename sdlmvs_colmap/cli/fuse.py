"""``sdlmvs fuse WS -o fused.ply``: multi-view consistent fusion of the depth maps (PLY + LAZ)."""
from __future__ import annotations

from pathlib import Path

from .dsm import word_or_positive

ORDER = 40
parse_spacing = word_or_positive("off", "a number of GSDs")  # --max-spacing


def add_fusion_arguments(p, d) -> None:
    """Fusion thresholds shared by fuse, mesh and dsm (``d``: a FusionOptions with defaults)."""
    g = p.add_argument_group("fusion")
    g.add_argument("--min-views", type=int, default=d.min_views,
                   help="views that must agree on a point, the reference included")
    g.add_argument("--max-reproj", type=float, default=d.max_reproj_px, help="reprojection error (px)")
    g.add_argument("--max-rel-depth", type=float, default=d.max_rel_depth, help="relative depth difference")
    g.add_argument("--min-confidence", type=float, default=d.min_confidence, help="network confidence")
    g.add_argument("--max-rel-sigma", type=float, default=d.max_rel_sigma,
                   help="drop pixels whose DHD sigma exceeds this fraction of their depth")
    g.add_argument("--two-view-sigma", type=float, default=d.two_view_max_rel_sigma,
                   help="pixels whose DHD sigma is at most this fraction of their depth need only 2 views")
    g.add_argument("--max-sources", type=int, default=d.max_sources, help="source views checked per image")
    g.add_argument("--outlier-neighbors", type=int, default=d.outlier_neighbors,
                   help="statistical outlier removal neighbours (0 = off)")
    g.add_argument("--depth-type", default=d.depth_type, choices=["auto", "geometric", "photometric"])
    g.add_argument("--seeing", default=d.seeing, choices=["all", "unoccluded"],
                   help="unoccluded: a point that fewer than --min-views views can see (outside the "
                        "others' frames, or behind a nearer surface there) needs only those, at least 2")
    g.add_argument("--emit-once", action="store_true", default=d.emit_once,
                   help="each surface spot once (COLMAP's fusion): drop the further samples of spots "
                        "that several views see (a lighter cloud with more empty cells on a fine grid)")
    g.add_argument("--max-spacing", type=parse_spacing, default=d.max_spacing, metavar="GSDS|off",
                   help="where a view's kept pixels lie farther apart than this many GSDs (the far field "
                        "of oblique photos), add samples inside their pixel quads, in horizontal cells no "
                        "measured point holds; flagged interpolated (LAZ: synthetic), not in the DSM")


def fusion_options(args):
    from ..fusion import FusionOptions

    return FusionOptions(min_views=args.min_views, max_reproj_px=args.max_reproj,
                         max_rel_depth=args.max_rel_depth, min_confidence=args.min_confidence,
                         max_rel_sigma=args.max_rel_sigma, two_view_max_rel_sigma=args.two_view_sigma,
                         max_sources=args.max_sources, outlier_neighbors=args.outlier_neighbors,
                         depth_type=args.depth_type, seeing=args.seeing, emit_once=args.emit_once,
                         max_spacing=args.max_spacing)


def register(subparsers) -> None:
    from ..fusion import FusionOptions

    p = subparsers.add_parser("fuse", help="fuse depth maps into a coloured point cloud",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="dense workspace: WS or WS/dense")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .ply (a .laz is written beside it)")
    p.add_argument("--no-laz", action="store_true", help="do not write the georeferenced .laz")
    add_fusion_arguments(p, FusionOptions())
    p.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import replace

    from ..fusion import fuse

    result = fuse(args.ws, args.output, replace(fusion_options(args), write_laz=not args.no_laz))
    print(f"{result.n_points} points ({result.n_primary} primary, {result.n_interpolated} sub-pixel) -> {result.ply}"
          + (f" and {result.laz}" if result.laz else ""))
    return 0
