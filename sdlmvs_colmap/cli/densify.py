"""``sdlmvs densify WS``: SDL-MVS depth maps for a COLMAP dense workspace (WS or WS/dense)."""
from __future__ import annotations

import argparse
from pathlib import Path

ORDER = 30


def register(subparsers) -> None:
    from ..densify import DensifyOptions

    d = DensifyOptions()
    p = subparsers.add_parser("densify", help="SDL-MVS depth/normal maps in COLMAP's dense format",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="workspace (WS/dense is used when present) or a COLMAP dense folder")
    p.add_argument("--views", type=int, default=d.views, help="views per reference, reference included")
    p.add_argument("--max-size", type=int, default=d.max_size, help="long side of the network input (px)")
    p.add_argument("--weights", default=d.weights, help="default, baseline or a weights file")
    p.add_argument("--device", default=d.device, help="auto, cpu or cuda")
    p.add_argument("--force", action="store_true", help="recompute images whose outputs exist")
    p.add_argument("--ray", metavar="ADDRESS|local", default=None,
                   help="run on Ray: 'local' starts one for this run, 'auto' or HOST:PORT joins a running "
                        "cluster (`ray start --head`); the workspace must be on storage every node sees")
    p.add_argument("--ray-workers", type=int, default=None, help="Ray workers (default: one per CPU)")
    p.add_argument("--ray-threads", type=int, default=d.ray_threads, help="torch threads per Ray worker")
    p.add_argument("--workers", type=int, default=None,
                   help="processes on this machine, the cores shared between them (default: one per core on a "
                        "CPU, at most 4, with four images a process to do; 1: this process only)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=d.precision,
                   help="network arithmetic (bf16: bfloat16 autocast; auto: bf16 on CPUs with AMX/AVX-512-BF16)")
    p.add_argument("--volume-mb", type=float, default=d.volume_mb,
                   help="memory bound: cost volumes are built in bands of at most this many MiB "
                        "(0: whole maps, the most memory)")
    p.add_argument("--no-filter-seeing", action="store_true",
                   help="geometric maps: always ask for two consistent sources, even where fewer see the pixel")
    p.add_argument("--no-slab", action="store_true",
                   help="one depth range per image, not per pixel from the scene slab (planes facing the "
                        "camera instead of parallel to the ground)")
    p.add_argument("--no-refine", action="store_true",
                   help="keep the network's depth: no ZNCC search inside its DHD range at full map resolution")
    p.add_argument("--zncc-weight", type=float, default=None, metavar="W",
                   help="weight of the classical 7x7 ZNCC score in the network's coarse stages (default: the "
                        "weights' own, 10 for the shipped default; 0: off, densify runs ~1.3x faster)")
    p.add_argument("--test-passes", type=int, default=None, choices=(1, 2, 3, 4), metavar="N",
                   help="network passes per image: as shot, mirrored left-right, turned 180 degrees, mirrored up-down; "
                        "each pixel keeps the lowest-sigma depth (default: the weights' own, 1; the network "
                        "time grows N-fold)")
    p.add_argument("--test-scales", type=scales_arg, default=None, metavar="S,S,...",
                   help="each pass also with the views resized by these factors, e.g. 1,0.75,1.5; each pixel keeps the "
                        "lowest-sigma depth (default: the weights' own, 1; the network time grows with the pixels)")
    p.set_defaults(func=run)


def scales_arg(text: str) -> tuple[float, ...]:
    """``--test-scales`` "1,0.75,1.5" -> (1.0, 0.75, 1.5)."""
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected factors separated by commas, e.g. 1,0.75,1.5; got {text!r}") from None


def run(args) -> int:
    import pycolmap

    if not args.debug:  # COLMAP's own per-image log lines; ours summarise them
        pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    from ..densify import DensifyOptions, densify
    from ..refine import RefineOptions
    from ..views import ViewOptions

    densify(args.ws, DensifyOptions(views=args.views, max_size=args.max_size, weights=args.weights,
                                    device=args.device, force=args.force, precision=args.precision,
                                    volume_mb=args.volume_mb or None, ray=args.ray, ray_workers=args.ray_workers,
                                    ray_threads=args.ray_threads, workers=args.workers,
                                    filter_seeing=not args.no_filter_seeing,
                                    refine=None if args.no_refine else RefineOptions(), zncc_weight=args.zncc_weight,
                                    test_passes=args.test_passes, test_scales=args.test_scales,
                                    view_options=ViewOptions(slab=not args.no_slab)))
    return 0
