"""``sdlmvs sfm IMAGES -o WS``: COLMAP structure from motion, georegistered to GPS, XMP attitude and GCPs."""
from __future__ import annotations

from pathlib import Path

ORDER = 10


def register(subparsers) -> None:
    from ..sfm import MAPPERS, MATCHERS, SfmOptions

    d = SfmOptions()
    p = subparsers.add_parser("sfm", help="photos -> sparse COLMAP model (WS/sparse) + WS/georef.json",
                              description=__doc__.splitlines()[0])
    p.add_argument("images", type=Path, help="folder of photos (jpg, png, tif)")
    p.add_argument("-o", "--output", type=Path, required=True, help="workspace folder")
    p.add_argument("--max-image-size", type=int, default=d.max_image_size, help="SIFT image size (px)")
    p.add_argument("--max-features", type=int, default=d.max_num_features)
    p.add_argument("--camera-model", default=d.camera_model, help="COLMAP camera model")
    p.add_argument("--matcher", choices=MATCHERS, default=d.matcher,
                   help="auto: exhaustive for small sets, else spatial (GPS) or sequential")
    p.add_argument("--mapper", choices=MAPPERS, default=d.mapper)
    p.add_argument("--fixed-intrinsics", action="store_true",
                   help="keep the EXIF focal length and zero distortion (a calibrated camera)")
    p.add_argument("--no-georef", action="store_true", help="keep COLMAP's frame even with GPS")
    add_gcp_arguments(p)
    p.add_argument("--seed", type=int, default=d.seed)
    p.set_defaults(func=run)


def add_gcp_arguments(p) -> None:
    p.add_argument("--gcp", type=Path, default=None, metavar="FILE",
                   help="ground control points in ODM's gcp_list.txt format (products in their CRS)")
    p.add_argument("--checkpoints", type=_names, default=(), metavar="NAME,NAME",
                   help="GCPs held out of the fit and only reported (needs --gcp)")
    p.add_argument("--focal-from-relative-altitude", action="store_true",
                   help="nadir flights without a calibrated camera: set the focal length so the model flies "
                        "as high above the ground as the drone's XMP RelativeAltitude says (only right when "
                        "it took off at the survey's ground level)")


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def georef_options(args):
    from ..georef import GeorefOptions

    return GeorefOptions(checkpoints=args.checkpoints)


def run(args) -> int:
    import pycolmap

    if not args.debug:  # COLMAP's own per-image log lines; ours summarise them
        pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    from .. import logger
    from ..sfm import SfmOptions, run_sfm

    opts = SfmOptions(max_image_size=args.max_image_size, max_num_features=args.max_features,
                      camera_model=args.camera_model, matcher=args.matcher, mapper=args.mapper,
                      refine_intrinsics=not args.fixed_intrinsics, georeference=not args.no_georef,
                      gcp_file=args.gcp, georef=georef_options(args), seed=args.seed,
                      focal_from_relative_altitude=args.focal_from_relative_altitude)
    res = run_sfm(args.images, args.output, opts)
    logger.info("%d/%d images registered%s; georef: %s", res.n_registered, res.n_images,
                f" (not: {', '.join(res.unregistered)})" if res.unregistered else "",
                res.georef.crs or res.georef.details.get("frame", "none"))
    return 0
