"""Structure from motion with pycolmap: photos -> sparse model in ``WS/sparse``, georegistered.

Workspace written by :func:`run_sfm`::

    WS/images/        the input images as COLMAP reads them (links, or normalised copies)
    WS/database.db    COLMAP feature/match database
    WS/sparse/        cameras.bin images.bin points3D.bin (+ rigs.bin frames.bin): largest model
    WS/georef.json    world frame: CRS - offset (GPS: UTM; GCPs: their CRS), or a local
                      levelled frame (crs null) when neither is usable
    WS/sfm.json       summary (counts, unregistered images, reprojection error, timings)

One COLMAP camera is shared per (EXIF make, model, width, height) group; camera poses follow
COLMAP's convention (``cam_from_world``, OpenCV axes).
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import logger
from .atomic import write_json
from .errors import SdlmvsError
from .gcp import load_gcps
from .georef import Georef, GeorefOptions, georegister, write_georef
from .images import prepare_images

MATCHERS = ("auto", "exhaustive", "spatial", "sequential")
MAPPERS = ("incremental", "global")


@dataclass
class SfmOptions:
    """Options of :func:`run_sfm`.

    ``matcher="auto"``: exhaustive up to ``exhaustive_max_images`` images, otherwise spatial
    when the images carry GPS, sequential when not. ``camera_model`` is any COLMAP model name.

    ``refine_intrinsics=False`` keeps the EXIF focal length and zero distortion fixed in
    bundle adjustment, for a calibrated camera. On a nadir flight at one height, focal length
    and vertical scale trade off exactly (stretching heights about the camera plane and the
    focal length by the same factor reprojects identically), so self-calibration can shift the
    surface by a fraction of a percent of the flying height even with RTK positions; a known
    calibration, oblique photos or ground control remove it.

    ``focal_from_relative_altitude`` (opt-in): on a nadir flight, rescale the focal length
    until the model flies as high above its median ground as the photos' XMP RelativeAltitude
    says (the drone's barometric height above its take-off point), with the focal length held
    fixed in a new bundle adjustment, then georegister again. Only right when the drone took
    off at the survey's ground level (a beach, a field), not from a roof or a hill.
    """

    max_image_size: int = 2000
    max_num_features: int = 8192
    camera_model: str = "SIMPLE_RADIAL"
    matcher: str = "auto"
    exhaustive_max_images: int = 60
    spatial_max_neighbors: int = 30
    spatial_max_distance_m: float = 150.0
    sequential_overlap: int = 10
    mapper: str = "incremental"
    refine_intrinsics: bool = True
    georeference: bool = True
    gcp_file: Path | None = None  # ODM gcp_list.txt; checkpoints: georef.checkpoints
    georef: GeorefOptions = field(default_factory=GeorefOptions)
    seed: int = 0
    num_threads: int = -1
    focal_from_relative_altitude: bool = False


@dataclass
class SfmResult:
    sparse: Path
    georef: Georef
    n_images: int
    n_registered: int
    unregistered: list[str]
    skipped: list[tuple[str, str]]  # unreadable input files and why
    n_points: int
    mean_reprojection_error_px: float
    matcher: str
    seconds: dict[str, float]
    focal_change_pct: float | None = None  # largest change of a focal length in BA, EXIF -> refined


def _matcher_for(opts: SfmOptions, n_images: int, has_gps: bool) -> str:
    if opts.matcher not in MATCHERS:
        raise SdlmvsError(f"unknown matcher {opts.matcher!r}; choose one of {', '.join(MATCHERS)}")
    if opts.matcher == "spatial" and not has_gps:
        raise SdlmvsError("spatial matching needs EXIF GPS, and these images have none")
    if opts.matcher != "auto":
        return opts.matcher
    if n_images <= opts.exhaustive_max_images:
        return "exhaustive"
    return "spatial" if has_gps else "sequential"


def replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished model folder into place, so a killed run never leaves half a model."""
    final.parent.mkdir(parents=True, exist_ok=True)
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def write_model(rec, folder: Path) -> None:
    """Write a ``pycolmap.Reconstruction`` as COLMAP .bin files into ``folder``, atomically."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rec.write(tmp)
    replace_dir(tmp, folder)


def run_sfm(images: Path, ws: Path, opts: SfmOptions = SfmOptions()) -> SfmResult:
    """Photos in ``images`` -> georegistered sparse model in ``ws/sparse``.

    Raises SdlmvsError for unusable input (see :func:`images.prepare_images`) and when no
    model can be built. The input folder is never written to.
    """
    import pycolmap

    if opts.mapper not in MAPPERS:
        raise SdlmvsError(f"unknown mapper {opts.mapper!r}; choose one of {', '.join(MAPPERS)}")
    if opts.camera_model not in _camera_models():
        raise SdlmvsError(f"unknown COLMAP camera model {opts.camera_model!r}")
    if opts.focal_from_relative_altitude and not opts.refine_intrinsics:
        raise SdlmvsError("--focal-from-relative-altitude replaces the focal length that --fixed-intrinsics keeps: "
                          "use one of them")
    ws = Path(ws)
    gcps = load_gcps(opts.gcp_file, opts.georef.checkpoints)  # a bad file fails before any work
    ws.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    imset = prepare_images(Path(images), ws / "images")
    gps = imset.gps()
    names = [im.name for im in imset.images]
    if gcps is not None:
        unknown = sorted({nm for p in gcps.points for nm, _, _ in p.observations} - set(names))
        if unknown:
            logger.warning("GCP observations in %d photos that are not among the images are ignored: %s",
                           len(unknown), ", ".join(unknown[:10]))
    matcher = _matcher_for(opts, len(names), len(gps) >= 2)
    pycolmap.set_random_seed(opts.seed)

    db = ws / "database.db"
    for stale in (db, ws / "database.db-shm", ws / "database.db-wal"):
        if stale.exists():
            stale.unlink()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.sift.max_num_features = opts.max_num_features
    extraction.num_threads = opts.num_threads
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    groups: dict[tuple, list[str]] = {}
    for im in imset.images:
        groups.setdefault(im.camera_key, []).append(im.name)
    # One extraction call per camera group with CameraMode.SINGLE: each call creates exactly
    # one camera, shared by the group (AUTO would give every image its own camera).
    for key, group in groups.items():
        logger.info("extracting features: %d images of camera %s %s %dx%d", len(group), *key)
        pycolmap.extract_features(db, imset.root, image_names=group, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction,
                                  device=pycolmap.Device.auto)
    seconds["features"] = time.perf_counter() - t0
    if not opts.refine_intrinsics:
        no_prior = [c.camera_id for c in _database_cameras(db) if not c.has_prior_focal_length]
        if no_prior:
            raise SdlmvsError(f"fixed intrinsics need the focal length from EXIF, and {len(no_prior)} "
                              f"camera(s) have none: refine them instead (drop --fixed-intrinsics)")

    t1 = time.perf_counter()
    logger.info("matching (%s)", matcher)
    common = matching_kwargs(opts)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db, **common)
    elif matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.ignore_z = True  # GPS altitude is the unreliable coordinate
        pairing.max_num_neighbors = opts.spatial_max_neighbors
        pairing.max_distance = opts.spatial_max_distance_m
        pycolmap.match_spatial(db, pairing_options=pairing, **common)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.sequential_overlap
        pycolmap.match_sequential(db, pairing_options=pairing, **common)
    seconds["matching"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    mapper_out = ws / ".mapper"
    if mapper_out.exists():
        shutil.rmtree(mapper_out)
    mapper_out.mkdir()
    logger.info("mapping (%s)", opts.mapper)
    if opts.mapper == "incremental":
        mopts = pycolmap.IncrementalPipelineOptions()
        mopts.random_seed = opts.seed
        mopts.num_threads = opts.num_threads
        mopts.min_model_size = min(mopts.min_model_size, max(2, len(names) // 2))
        mopts.ba_refine_focal_length = mopts.ba_refine_extra_params = opts.refine_intrinsics
        models = pycolmap.incremental_mapping(db, imset.root, mapper_out, options=mopts)
    else:
        gopts = pycolmap.GlobalPipelineOptions()
        gopts.random_seed = opts.seed
        gopts.num_threads = opts.num_threads
        ba = gopts.mapper.bundle_adjustment
        ba.refine_focal_length = ba.refine_extra_params = opts.refine_intrinsics
        models = pycolmap.global_mapping(db, imset.root, mapper_out, options=gopts)
    shutil.rmtree(mapper_out)
    seconds["mapping"] = time.perf_counter() - t2
    if not models:
        raise SdlmvsError(f"COLMAP could not build a model from the {len(names)} images "
                          "(too little overlap or texture?)")
    rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    unregistered = [n for n in names if n not in registered]
    if len(models) > 1:
        logger.warning("COLMAP built %d separate models; keeping the largest (%d images)",
                       len(models), len(registered))
    if unregistered:
        logger.warning("%d of %d images not registered: %s", len(unregistered), len(names),
                       ", ".join(unregistered))

    t3 = time.perf_counter()
    if opts.georeference:
        georef = georegister(rec, imset.meta(), opts.georef, gcps)
    else:
        georef = Georef(crs=None, method="none", details={"frame": "colmap", "reason": "georeferencing disabled"})
    if opts.georeference and opts.focal_from_relative_altitude:
        georef = focal_from_relative_altitude(rec, imset.meta(), opts.georef, gcps, georef)
    seconds["georef"] = time.perf_counter() - t3
    focal_change = _focal_change_pct(db, rec)
    off_nadir = georef.details.get("median_off_nadir_deg")
    if opts.refine_intrinsics and focal_change is not None and abs(focal_change) > 0.1 \
            and off_nadir is not None and off_nadir < 15 and "focal_from_relative_altitude" not in georef.details:
        logger.warning("nadir flight with a self-calibrated focal length (%+.2f %% from its EXIF value): focal "
                       "length and vertical scale are not separable here, so absolute heights can be off by "
                       "the focal length's relative error times the flying height; use a calibrated camera "
                       "(--fixed-intrinsics), oblique photos or ground control", focal_change)
    write_model(rec, ws / "sparse")
    write_georef(ws / "georef.json", georef)
    seconds["total"] = time.perf_counter() - t0
    result = SfmResult(
        sparse=ws / "sparse", georef=georef, n_images=len(names), n_registered=len(registered),
        unregistered=unregistered, skipped=imset.skipped, n_points=rec.num_points3D(),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
        matcher=matcher, seconds=seconds, focal_change_pct=focal_change)
    summary = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(result).items() if k != "georef"}
    write_json(ws / "sfm.json", summary)
    logger.info("registered %d of %d images, %d points, reprojection error %.2f px",
                result.n_registered, result.n_images, result.n_points, result.mean_reprojection_error_px)
    return result


def matching_kwargs(opts: SfmOptions) -> dict:
    """Keyword arguments of pycolmap's ``match_*`` for ``opts``: its threads and a seeded
    geometric verification (its RANSAC runs on the matcher's worker threads, which
    ``set_random_seed`` does not reach: unseeded, a rerun verifies other inliers)."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = opts.seed
    return {"matching_options": matching, "verification_options": verification, "device": pycolmap.Device.auto}


def focal_from_relative_altitude(rec, meta: dict, georef_opts, gcps, georef, max_rounds: int = 3,
                                 tolerance: float = 0.01):
    """Scale the cameras' focal lengths by the depth-scale error that ``georef``'s
    ``agl_check`` measured (model height above its median ground / XMP RelativeAltitude),
    bundle-adjust with them fixed and georegister again, until the two heights agree within
    ``tolerance``. Returns the new Georef (``details["focal_from_relative_altitude"]`` says
    what changed); where the check does not apply it returns ``georef`` with a warning."""
    import pycolmap

    d = georef.details
    agl = d.get("agl_check")
    why = ("no RelativeAltitude in the photos' XMP" if not agl else "ground control sets the scale" if d.get("n_gcp")
           else "not a nadir flight" if (d.get("median_off_nadir_deg") or 90.0) >= 15
           else "the ground is not flat enough to stand for the take-off point"
           if agl["ground_relief_m"] >= 0.25 * agl["relative_altitude_m"] else None)
    if why:
        logger.warning("focal length from the relative altitude not applied: %s", why)
        return georef

    def focals() -> dict[int, float]:
        return {cid: float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))
                for cid, cam in rec.cameras.items()}

    focal = focals()
    ratios = [agl["ratio"]]
    for _ in range(max_rounds):
        if abs(ratios[-1] - 1.0) < tolerance:
            break
        for cam in rec.cameras.values():
            p = np.array(cam.params)
            p[cam.focal_length_idxs()] /= ratios[-1]
            cam.params = p
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = False
        pycolmap.bundle_adjustment(rec, ba)
        georef = georegister(rec, meta, georef_opts, gcps)
        ratios.append(georef.details["agl_check"]["ratio"])
    after = focals()
    georef.details["focal_from_relative_altitude"] = {
        "focal_px_before": focal, "focal_px_after": after, "agl_ratios": ratios}
    logger.info("focal length from the relative altitude: %s px -> %s px (model/barometric height %s)",
                ", ".join(f"{v:.0f}" for v in focal.values()), ", ".join(f"{v:.0f}" for v in after.values()),
                " -> ".join(f"{r:.3f}" for r in ratios))
    return georef


def _database_cameras(db: Path) -> list:
    """The cameras feature extraction wrote into the database (focal lengths from EXIF)."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        return database.read_all_cameras()
    finally:
        database.close()


def _focal_change_pct(db: Path, rec) -> float | None:
    """The largest relative change (%) of a camera's focal length from its EXIF prior in
    the database to the refined model; None when no camera had an EXIF focal length."""
    prior = {c.camera_id: c.mean_focal_length() for c in _database_cameras(db) if c.has_prior_focal_length}
    changes = [100.0 * (cam.mean_focal_length() / prior[i] - 1.0) for i, cam in rec.cameras.items() if i in prior]
    return max(changes, key=abs) if changes else None


def _camera_models() -> set[str]:
    import pycolmap

    return set(pycolmap.CameraModelId.__members__) - {"INVALID"}


def reconstruction_from_poses(cameras: list[dict], points: np.ndarray | None = None):
    """A ``pycolmap.Reconstruction`` from known PINHOLE cameras (synthetic flights, tests).

    cameras: dicts with "name", "K" (3x3, **pixel-centre** convention), "cam_from_world" (4x4),
    "width", "height". points: optional (m, 3) world points; each becomes a 3D point observed
    by every camera that sees it in front and inside the image (exact projections).
    """
    import pycolmap

    from .geometry import centre_to_colmap_K, project

    rec = pycolmap.Reconstruction()
    image_obs: list[list[np.ndarray]] = []
    for i, cam in enumerate(cameras, start=1):
        K = centre_to_colmap_K(np.asarray(cam["K"], dtype=np.float64))
        c = pycolmap.Camera.create_from_model_name(i, "PINHOLE", float(K[0, 0]), int(cam["width"]), int(cam["height"]))
        c.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        rec.add_camera_with_trivial_rig(c)
        T = np.asarray(cam["cam_from_world"], dtype=np.float64)
        if points is not None and len(points):
            u, v, z = project(points, np.asarray(cam["K"], dtype=np.float64), T)
            vis = (z > 0) & (u > -0.5) & (v > -0.5) & (u < cam["width"] - 0.5) & (v < cam["height"] - 0.5)
            idx = np.flatnonzero(vis)
            xy = np.stack([u[idx] + 0.5, v[idx] + 0.5], 1)  # COLMAP keypoints: corner origin
        else:
            idx, xy = np.zeros(0, int), np.zeros((0, 2))
        image_obs.append([idx, xy])
        im = pycolmap.Image(name=cam["name"], keypoints=xy, camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(T[:3, :4]))
    if points is not None:
        tracks: dict[int, list] = {}
        for img_id, (idx, _) in enumerate(image_obs, start=1):
            for p2d, p in enumerate(idx):
                tracks.setdefault(int(p), []).append(pycolmap.TrackElement(img_id, p2d))
        for p, elems in sorted(tracks.items()):
            if len(elems) < 2:
                continue
            rec.add_point3D(points[p], pycolmap.Track(elems))  # also links the observations
    return rec
