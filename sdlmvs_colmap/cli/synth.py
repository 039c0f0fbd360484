"""``sdlmvs synth whu|flight OUT``: write synthetic training data or a synthetic drone flight."""
from __future__ import annotations

ORDER = 90


def register(subparsers) -> None:
    p = subparsers.add_parser("synth", help="generate synthetic aerial data (WHU-MVS set or drone flight)",
                              description="Write a synthetic WHU-MVS/LuoJia-MVS training set with "
                                          "ground-truth depth, or a synthetic drone flight.")
    sub = p.add_subparsers(dest="kind", metavar="KIND", required=True)

    w = sub.add_parser("whu", help="a WHU-MVS / LuoJia-MVS layout dataset with ground-truth depth")
    w.add_argument("out", help="dataset root to write (created; existing complete scenes are kept)")
    w.add_argument("--scenes", type=int, default=10, help="number of towns (default 10)")
    w.add_argument("--views", type=int, default=5, choices=(3, 5), help="views per sample (default 5)")
    w.add_argument("--samples", type=int, default=8, help="samples per scene (default 8)")
    w.add_argument("--seed", type=int, default=0, help="different seeds give disjoint scenes (default 0)")
    w.add_argument("--width", type=int, default=768)
    w.add_argument("--height", type=int, default=384)
    w.add_argument("--gsd", type=float, default=0.1, help="ground sample distance, m (default 0.1)")
    w.add_argument("--altitude", type=float, default=150.0, help="flying height above ground, m")
    w.add_argument("--oblique", type=float, default=0.0, metavar="DEG",
                   help="tilt of the source views, degrees (default 0: all nadir)")
    w.add_argument("--format", choices=("whu", "luojia"), default="whu", help="folder naming (default whu)")
    w.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    w.add_argument("--no-resume", action="store_true", help="rewrite scenes that are already complete")
    w.set_defaults(func=run)

    f = sub.add_parser("flight", help="a raw drone flight: EXIF GPS JPEGs, dsm_gt.tif, truth.json")
    f.add_argument("out", help="folder to write (images/, dsm_gt.tif, truth.json)")
    f.add_argument("--n-images", type=int, default=20)
    f.add_argument("--width", type=int, default=1600)
    f.add_argument("--height", type=int, default=1200)
    f.add_argument("--altitude", type=float, default=80.0, help="flying height above ground, m (default 80)")
    f.add_argument("--oblique", action="store_true", help="tilt images in turn forward/right/back/left")
    f.add_argument("--oblique-deg", type=float, default=30.0)
    f.add_argument("--gps-sigma-h", type=float, default=0.8, help="EXIF horizontal noise, m")
    f.add_argument("--gps-sigma-v", type=float, default=1.5, help="EXIF altitude noise, m")
    f.add_argument("--alt-drift", type=float, default=0.0, help="EXIF altitude drift per image, m")
    f.add_argument("--alt-walk", type=float, default=0.0, help="EXIF altitude random walk per image (std), m")
    f.add_argument("--gps", default="consumer", metavar="consumer|rtk|none", help="GPS error model (rtk: 2/3 cm + RTK tags)")
    f.add_argument("--xmp", action="store_true", help="write DJI XMP: gimbal attitude, RelativeAltitude, RTK flags")
    f.add_argument("--slope", type=float, default=0.0, metavar="DEG", help="planar terrain slope")
    f.add_argument("--relief", type=float, default=None, metavar="M", help="terrain undulation (peak to peak)")
    f.add_argument("--mission", default="constant", metavar="constant|terrain-following", help="constant altitude or terrain following")
    f.add_argument("--gcps", type=int, default=0, metavar="N", help="lay N ground targets, write gcp_list.txt")
    f.add_argument("--family", choices=("A", "B"), default="A", help="B: the held-out scene family (test only)")
    f.add_argument("--lat", type=float, default=47.37, help="origin latitude (default 47.37)")
    f.add_argument("--lon", type=float, default=8.54, help="origin longitude (default 8.54)")
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=run)


def run(args) -> int:
    from .. import logger
    from ..errors import SdlmvsError
    from ..synth import FlightOptions, WhuOptions, write_flight, write_whu_dataset

    if args.kind == "whu":
        if args.width < 8 or args.height < 8 or args.samples < 1 or args.workers < 1:
            raise SdlmvsError("need --width/--height >= 8, --samples >= 1 and --workers >= 1")
        opts = WhuOptions(width=args.width, height=args.height, gsd=args.gsd, altitude=args.altitude,
                          samples_per_scene=args.samples, oblique_deg=args.oblique, layout=args.format)
        names = write_whu_dataset(args.out, scenes=args.scenes, views=args.views, seed=args.seed,
                                  options=opts, workers=args.workers, resume=not args.no_resume)
        logger.info("%d scenes x %d samples x %d views in %s", len(names), args.samples, args.views, args.out)
        return 0
    if args.width < 8 or args.height < 8:
        raise SdlmvsError("need --width and --height >= 8")
    opts = FlightOptions(n_images=args.n_images, width=args.width, height=args.height,
                         altitude_agl=args.altitude, oblique=args.oblique, oblique_deg=args.oblique_deg,
                         gps_sigma_h=args.gps_sigma_h, gps_sigma_v=args.gps_sigma_v,
                         alt_drift=args.alt_drift, alt_walk=args.alt_walk, gps=args.gps, xmp=args.xmp,
                         terrain_slope_deg=args.slope, terrain_relief=args.relief, mission=args.mission,
                         n_gcps=args.gcps, family=args.family, origin_lat=args.lat, origin_lon=args.lon,
                         seed=args.seed)
    write_flight(args.out, opts)
    return 0
