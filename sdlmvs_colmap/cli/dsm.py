"""``sdlmvs dsm WS -o dsm.tif``: georeferenced DSM (COG) with uncertainty, mask and hillshade."""
from __future__ import annotations

import argparse
from pathlib import Path

ORDER = 44


def word_or_positive(word: str, unit: str = "metres"):
    """An argparse type: ``word`` (None) or a positive number (of ``unit``)."""
    def parse(text: str) -> float | None:
        if text == word:
            return None
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"takes {word!r} or {unit}, not {text!r}") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, not {value}")
        return value
    return parse


parse_gsd = word_or_positive("auto")  # --gsd
parse_off = word_or_positive("off")  # --sigma-weight-floor, --terrain-window


def register(subparsers) -> None:
    from ..dsm import DsmOptions
    from ..fusion import FusionOptions
    from .fuse import add_fusion_arguments

    d = DsmOptions()
    p = subparsers.add_parser("dsm", help="rasterise the fused cloud into a georeferenced DSM",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="georeferenced dense workspace: WS or WS/dense")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .tif")
    p.add_argument("--gsd", type=parse_gsd, default=None, metavar="auto|M",
                   help="cell size in metres (default auto: the depth maps' ground sample distance)")
    p.add_argument("--percentile", type=float, default=d.percentile, help="per-cell height percentile")
    p.add_argument("--sigma-weight-floor", type=parse_off, default=d.sigma_weight_floor_m, metavar="off|M",
                   help="weight points in a cell's percentile by 1/max(sigma, M)^2 (default %(default)s m)")
    p.add_argument("--no-fill", action="store_true", help="leave gaps as nodata")
    p.add_argument("--no-support", action="store_true",
                   help=f"fill empty cells by interpolation only, not first from the cloud fused with "
                        f"{d.support_min_views} agreeing views")
    p.add_argument("--no-survey-fill", action="store_true",
                   help="fill only holes enclosed by data, not open gaps inside the photos' footprint")
    p.add_argument("--survey-reach", type=float, default=d.survey_reach_m, metavar="M",
                   help="fill open gaps only this far (m) from measured cells (default %(default)s)")
    p.add_argument("--survey-terrain", type=parse_off, default=d.survey_terrain_window_m, metavar="off|M",
                   help="count the photos that see a cell at a ground model opened over this many metres "
                        "(default %(default)s; off: on one plane at the cloud's low ground)")
    p.add_argument("--terrain-window", type=parse_off, default=d.fill_terrain_window_m, metavar="off|M",
                   help="holes bordering the terrain are filled no higher than a ground model opened over "
                        "this many metres (default %(default)s; off: a plane through each hole's border)")
    p.add_argument("--min-island", type=float, default=d.min_island_m2, metavar="M2",
                   help="drop isolated measured patches smaller than this (m^2; default %(default)s)")
    p.add_argument("--points", type=Path, default=None, help="a fused .ply from `sdlmvs fuse` (default: fuse now)")
    p.add_argument("--no-images", action="store_true", help="skip the hillshade and colour-relief PNGs")
    add_fusion_arguments(p, FusionOptions())
    p.set_defaults(func=run)


def run(args) -> int:
    from ..dsm import DsmOptions, make_dsm
    from .fuse import fusion_options

    r = make_dsm(args.ws, args.output, DsmOptions(
        gsd=args.gsd, percentile=args.percentile, sigma_weight_floor_m=args.sigma_weight_floor, fill=not args.no_fill,
        support_min_views=None if args.no_support else DsmOptions().support_min_views, fill_survey=not args.no_survey_fill,
        survey_reach_m=args.survey_reach, survey_terrain_window_m=args.survey_terrain,
        fill_terrain_window_m=args.terrain_window, min_island_m2=args.min_island,
        points=args.points,
        fusion=fusion_options(args), images=not args.no_images))
    print(f"DSM {r.shape[1]}x{r.shape[0]} cells at {r.gsd:.3f} m, {r.crs}, "
          f"{100 * r.completeness:.1f} % measured -> {r.dsm}")
    return 0
