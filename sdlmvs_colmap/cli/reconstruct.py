"""``sdlmvs reconstruct IMAGES -o OUT``: photos -> georeferenced DSM, mesh and point cloud."""
from __future__ import annotations

from pathlib import Path

from .densify import scales_arg
from .dsm import parse_gsd
from .sfm import add_gcp_arguments, georef_options

ORDER = 5


def register(subparsers) -> None:
    p = subparsers.add_parser("reconstruct", help="photos -> DSM, mesh and cloud in one command (all stages)",
                              description=__doc__.splitlines()[0])
    p.add_argument("images", type=Path, help="folder of overlapping photos (EXIF GPS for a georeferenced DSM)")
    p.add_argument("-o", "--output", type=Path, required=True, help="output folder (fixed layout, resumable)")
    p.add_argument("--views", type=int, default=5, help="views per reference in densify, reference included")
    p.add_argument("--max-size", type=int, default=1600, help="long side of the dense images (px)")
    p.add_argument("--depth-size", type=int, default=None,
                   help="long side of the depth maps (default: --max-size on CUDA, at most 800 on CPU)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    p.add_argument("--dsm-gsd", type=parse_gsd, default=None, metavar="auto|M", help="DSM cell size (default: image GSD)")
    p.add_argument("--weights", default="default", help="default, baseline or a weights file")
    p.add_argument("--mesh", choices=("tsdf", "poisson"), default="tsdf", help="meshing method")
    p.add_argument("--fixed-intrinsics", action="store_true",
                   help="sfm keeps the EXIF focal length and zero distortion (a calibrated camera)")
    p.add_argument("--adapt", type=float, default=None, metavar="MINUTES",
                   help="fine-tune the network for MINUTES on these photos and the depth a first densify "
                        "confirms (self-supervised), then densify again with it")
    p.add_argument("--ray", metavar="ADDRESS|local", default=None,
                   help="densify (and with --split the blocks' SfM) on Ray ('local' or a running cluster's "
                        "HOST:PORT), see `sdlmvs densify --help`")
    p.add_argument("--ray-workers", type=int, default=None, help="Ray workers (default: one per CPU)")
    p.add_argument("--ray-threads", type=int, default=1, help="threads per Ray worker")
    p.add_argument("--workers", type=int, default=None,
                   help="densify's processes on this machine (default: one per core on a CPU, at most 4)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="network arithmetic in adapt and densify (auto: bf16 autocast on CPUs with "
                        "AMX/AVX-512-BF16, else fp32)")
    p.add_argument("--split", type=int, default=None, metavar="N",
                   help="large flights: overlapping blocks of about N photos each (SfM and densify per block, "
                        "products merged by area tile); flights of N photos or fewer run as one block")
    p.add_argument("--no-merged-laz", action="store_true",
                   help="with --split: LAZ per tile only, no merged fused.laz (its serial merge is what "
                        "limits very large surveys)")
    add_gcp_arguments(p)
    p.add_argument("--no-slab", action="store_true", help="densify with one depth range per image (`sdlmvs densify --help`)")
    p.add_argument("--no-refine", action="store_true",
                   help="densify keeps the network's depth (no photometric refinement, `sdlmvs densify --help`)")
    p.add_argument("--zncc-weight", type=float, default=None, metavar="W",
                   help="densify with the classical ZNCC prior at weight W (`sdlmvs densify --help`; default: the weights' own, "
                        "10 for the shipped default; 0: off)")
    p.add_argument("--test-passes", type=int, default=None, choices=(1, 2, 3, 4), metavar="N",
                   help="densify's network passes per image (`sdlmvs densify --help`; default: the weights' own, 1)")
    p.add_argument("--test-scales", type=scales_arg, default=None, metavar="S,S,...",
                   help="densify's view scales per pass, e.g. 1,0.75,1.5 (`sdlmvs densify --help`; default: the "
                        "weights' own, 1)")
    p.add_argument("--force", action="store_true",
                   help="redo every stage; also allows writing into a folder that holds something else")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..reconstruct import ReconstructOptions, reconstruct
    from ..sfm import SfmOptions
    from ..split import SplitOptions

    reconstruct(args.images, args.output, ReconstructOptions(
        views=args.views, max_size=args.max_size, depth_size=args.depth_size, device=args.device, dsm_gsd=args.dsm_gsd,
        weights=args.weights, force=args.force, mesh_method=args.mesh, adapt_minutes=args.adapt, ray=args.ray,
        ray_workers=args.ray_workers, ray_threads=args.ray_threads, workers=args.workers, precision=args.precision, split=args.split, slab=not args.no_slab,
        refine=not args.no_refine, zncc_weight=args.zncc_weight,
        test_passes=args.test_passes, test_scales=args.test_scales, split_options=SplitOptions(merged_laz=False) if args.no_merged_laz else None,
        sfm=SfmOptions(refine_intrinsics=not args.fixed_intrinsics, gcp_file=args.gcp,
                       georef=georef_options(args), focal_from_relative_altitude=args.focal_from_relative_altitude)))
    return 0
