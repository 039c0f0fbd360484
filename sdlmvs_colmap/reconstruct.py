"""Photos -> georeferenced DSM, mesh and point cloud in one call: the ``reconstruct`` flow.

Composes the stages sfm -> undistort -> densify -> fuse -> mesh -> dsm into a fixed layout::

    OUT/sparse/  OUT/georef.json          georegistered COLMAP model (OUT is the sfm workspace)
    OUT/dense/                            COLMAP dense workspace with our depth/normal/confidence maps
    OUT/fused.ply OUT/fused.laz OUT/mesh.ply OUT/mesh.glb
    OUT/dsm.tif OUT/dsm_uncertainty.tif OUT/dsm_hillshade.png
    OUT/report.json OUT/report.html OUT/log.txt

Resume: a finished stage leaves ``OUT/.sdlmvs/<stage>.json``; a rerun skips it (densify also
skips finished images), ``force`` redoes everything. ``OUT/.sdlmvs/project.json`` ties OUT to
its input folder, so a different project is never overwritten by accident.
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np

from . import __version__, logger
from .adapt import AdaptOptions, adapt, tie_point_agreement
from .atomic import linked_tree, sweep_temporaries, write_json
from .densify import DensifyOptions, densify, resolve_device
from .dsm import DsmOptions, completeness_text, make_dsm
from .errors import SdlmvsError
from .fusion import FusionOptions, fuse
from .gcp import load_gcps
from .images import discover_images
from .mesh import MeshOptions, mesh
from .model.weights import resolve_weights, weights_checksum
from .refine import RefineOptions
from .sfm import SfmOptions, run_sfm
from .split import SplitOptions
from .undistort import UndistortOptions, undistort
from .views import ViewOptions

STATE_DIR = ".sdlmvs"
MIN_REGISTERED = 3
# Share of the total run time each stage takes on a typical flight: drives the overall %.
STAGE_WEIGHTS = {"sfm": 25, "undistort": 5, "densify": 45, "fuse": 10, "mesh": 8, "dsm": 7}
# Bytes per dense-map pixel that densify writes: depth x2, normals (3 ch) x2, confidence, sigma.
DENSE_BYTES_PER_PIXEL = 4 * (2 + 6 + 2)
CPU_DEPTH_SIZE = 800


@dataclass
class ReconstructOptions:
    views: int = 5
    max_size: int = 1600  # long side of the undistorted images
    # Long side of the depth maps. None: max_size on CUDA; on a CPU at most CPU_DEPTH_SIZE, as
    # OpenMVS computes its depth maps at half resolution: 4x fewer pixels, ~4x faster.
    depth_size: int | None = None
    device: str = "auto"
    dsm_gsd: float | None = None  # None: from the images' GSD
    weights: str | None = "default"  # None: fixed-seed random init (plumbing tests only)
    force: bool = False
    mesh_method: str = "tsdf"
    adapt_minutes: float | None = None  # self-supervised adaptation (OUT/adapt/weights.pt) before densify
    ray: str | None = None  # densify on Ray: "local" or a cluster address (DensifyOptions.ray)
    ray_workers: int | None = None  # None: one per ``ray_threads`` CPUs of the cluster
    ray_threads: int = 1
    workers: int | None = None  # densify's local processes (DensifyOptions.workers); None: auto
    precision: str = "auto"  # the network's arithmetic in adapt and densify (DensifyOptions.precision)
    slab: bool = True  # per-pixel depth ranges from the scene slab (ViewOptions.slab)
    refine: bool = True  # densify's photometric refinement (DensifyOptions.refine, refine.py)
    zncc_weight: float | None = None  # densify's classical ZNCC prior (DensifyOptions.zncc_weight)
    test_passes: int | None = None  # densify's network passes per image (DensifyOptions.test_passes)
    test_scales: tuple[float, ...] | None = None  # densify's view scales per pass (DensifyOptions.test_scales)
    sfm: SfmOptions = field(default_factory=SfmOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    # Photos per block: a flight with more photos takes the split-merge path (split.py).
    split: int | None = None
    split_options: SplitOptions | None = None  # None: SplitOptions() defaults


@dataclass
class ReconstructResult:
    out: Path
    report: dict


def _jsonable(obj):
    if is_dataclass(obj):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def check_output_folder(images: Path, out: Path, force: bool) -> None:
    """Refuse an OUT that lies inside the input or holds another project (unless ``force``)."""
    images, out = images.resolve(), out.resolve()
    if out == images or images in out.parents:
        raise SdlmvsError(f"output folder {out} is inside the input folder {images}; "
                          "choose an output folder outside it (inputs are never written to)")
    if not out.exists():
        return
    if not out.is_dir():
        raise SdlmvsError(f"output path {out} exists and is not a folder")
    project = out / STATE_DIR / "project.json"
    if project.exists():
        recorded = json.loads(project.read_text()).get("images")
        if recorded != str(images) and not force:
            raise SdlmvsError(f"{out} holds the reconstruction of a different folder ({recorded}); "
                              "use another output folder or --force to overwrite it")
    elif any(out.iterdir()) and not force:
        raise SdlmvsError(f"{out} exists and is not an sdlmvs output folder; "
                          "use an empty or new folder, or --force to write into it")


def check_disk_space(out: Path, n_images: int, max_size: int, largest_wh: tuple[int, int]) -> int:
    """Raise when the free space under ``out`` is below the run's estimated need; return it."""
    w, h = largest_wh
    scale = min(1.0, max_size / max(w, h))
    dense_px = int(w * scale) * int(h * scale)
    # Undistorted copies (~JPEG-sized), dense maps, products (~ a few dense maps' worth), database.
    need = n_images * dense_px * (3 + DENSE_BYTES_PER_PIXEL) + 4 * dense_px * 16 + 200 * 2**20
    probe = out if out.exists() else out.parent
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < need:
        raise SdlmvsError(f"not enough disk space under {probe}: about {need / 2**30:.1f} GiB needed, "
                          f"{free / 2**30:.1f} GiB free")
    return need


def _largest_size(files: list[Path]) -> tuple[int, int]:
    """Largest (width, height) among the images, from their headers (corrupt files ignored)."""
    from PIL import Image

    best = (1, 1)
    for f in files:
        try:
            with Image.open(f) as im:
                if im.size[0] * im.size[1] > best[0] * best[1]:
                    best = im.size
        except OSError:
            continue
    return best


class _Progress:
    """Logs a stage line with the overall percentage, weighted by typical stage durations."""

    def __init__(self):
        self.total = sum(STAGE_WEIGHTS.values())
        self.done = 0

    def start(self, name: str, index: int) -> None:
        logger.info("[%d/%d %s] %3.0f %% overall", index, len(STAGE_WEIGHTS), name,
                    100 * self.done / self.total)

    def finish(self, name: str) -> None:
        self.done += STAGE_WEIGHTS.get(name, 0)  # adapt takes its own fixed budget


def _file_summary(path: Path) -> str:
    size = path.stat().st_size
    return f"{path.name} ({size / 2**20:.1f} MiB)" if size >= 2**20 else f"{path.name} ({size / 1024:.0f} KiB)"


def reconstruct(images: Path, out: Path, opts: ReconstructOptions | None = None) -> ReconstructResult:
    """Run the whole flow; returns the report (also written to ``out/report.json``)."""
    opts = opts or ReconstructOptions()
    images, out = Path(images), Path(out)
    if opts.views < 2:
        raise SdlmvsError(f"--views must be at least 2, got {opts.views}")
    if opts.split is not None and opts.split < 2:
        raise SdlmvsError(f"--split takes the number of photos per block (at least 2), got {opts.split}")
    if opts.adapt_minutes is not None and opts.adapt_minutes <= 0:
        raise SdlmvsError(f"--adapt takes a positive number of minutes, got {opts.adapt_minutes}")
    # Everything that can be checked up front is, before any work or any write.
    files = discover_images(images)  # missing path, empty folder, no images: one clear line
    if len(files) < 2:
        raise SdlmvsError(f"only {len(files)} image in {images}: a reconstruction needs overlapping photos "
                          f"(at least {MIN_REGISTERED})")
    check_output_folder(images, out, opts.force)
    load_gcps(opts.sfm.gcp_file, opts.sfm.georef.checkpoints)
    device = resolve_device(opts.device)
    if opts.weights is not None:
        resolve_weights(opts.weights)
    check_disk_space(out, len(files), opts.max_size, _largest_size(files))
    out.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(out)  # half-written products of a killed run

    state = out / STATE_DIR
    if opts.force and state.exists():
        shutil.rmtree(state)
    state.mkdir(exist_ok=True)
    write_json(state / "project.json", {"images": str(images.resolve()), "version": __version__})

    # log.txt gets the full INFO log whatever the console shows; reruns append to it.
    log_handler = logging.FileHandler(out / "log.txt", encoding="utf-8")
    log_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log_handler.setLevel(logging.INFO)
    logger.addHandler(log_handler)
    old_level = logger.level
    logger.setLevel(min(old_level or logging.INFO, logging.INFO))
    logger.info("sdlmvs-colmap %s: %s -> %s on %s", __version__, images, out, device)
    try:
        if opts.split is not None and len(files) > opts.split:
            from .split import run_split

            report = run_split(images, out, opts, device, state)
        else:
            report = _run_stages(images, out, opts, device, state)
    finally:
        logger.removeHandler(log_handler)
        logger.setLevel(old_level)
        log_handler.close()
    return ReconstructResult(out=out, report=report)


def densify_options(opts: ReconstructOptions, depth_size: int, weights: str | None, device: str) -> DensifyOptions:
    """The densify stage's options (``weights``: the given or the adapted ones)."""
    return DensifyOptions(
        views=opts.views, max_size=depth_size, weights=weights, device=device, force=opts.force,
        ray=opts.ray, ray_workers=opts.ray_workers, ray_threads=opts.ray_threads, workers=opts.workers,
        precision=opts.precision, view_options=ViewOptions(slab=opts.slab),
        refine=RefineOptions() if opts.refine else None, zncc_weight=opts.zncc_weight,
        test_passes=opts.test_passes, test_scales=opts.test_scales)


def _run_stages(images: Path, out: Path, opts: ReconstructOptions, device: str, state: Path) -> dict:
    progress = _Progress()
    stages: dict[str, dict] = {}
    results: dict[str, dict] = {}

    def stage(index: int, name: str, fn, optional: bool = False):
        """Run (or resume) one stage. An ``optional`` stage that cannot make its product logs
        why and returns None, so the later stages and the report still come."""
        marker = state / f"{name}.json"
        progress.start(name, index)
        if marker.exists():
            results[name] = json.loads(marker.read_text())
            stages[name] = {"seconds": results[name].get("_seconds", 0.0), "skipped": True}
            logger.info("[%d/%d %s] already done, skipped", index, len(STAGE_WEIGHTS), name)
        else:
            t0 = time.perf_counter()
            try:
                res = _jsonable(fn())
            except SdlmvsError as e:
                if not optional:
                    raise
                logger.warning("[%d/%d %s] no %s product: %s", index, len(STAGE_WEIGHTS), name, name, e)
                stages[name] = {"seconds": time.perf_counter() - t0, "skipped": False, "failed": str(e)}
                progress.finish(name)
                return None
            res["_seconds"] = time.perf_counter() - t0
            write_json(marker, res)
            results[name] = res
            stages[name] = {"seconds": res["_seconds"], "skipped": False}
        progress.finish(name)
        return results[name]

    def run_sfm_checked():
        res = run_sfm(images, out, opts.sfm)
        if res.n_registered < MIN_REGISTERED:
            raise SdlmvsError(f"only {res.n_registered} of {res.n_images} images registered "
                              f"(at least {MIN_REGISTERED} needed): the photos share too little overlap")
        return res

    sfm_res = stage(1, "sfm", run_sfm_checked)
    georef = json.loads((out / "georef.json").read_text())
    if not georef.get("crs"):
        logger.warning("no real coordinates (%s): products are in the %s frame", georef.get("reason", "no GPS or GCPs"),
                       georef.get("frame", "colmap"))
    stage(2, "undistort", lambda: undistort(out, UndistortOptions(max_size=opts.max_size, force=opts.force)))
    depth_size = opts.depth_size or (opts.max_size if device == "cuda" else min(opts.max_size, CPU_DEPTH_SIZE))
    logger.info("depth maps at %d px on the long side (%s)", depth_size, device)
    weights = opts.weights
    unadapted = state / "unadapted_stereo"
    if opts.adapt_minutes:
        adapt_opts = AdaptOptions(minutes=opts.adapt_minutes, weights=opts.weights, max_size=depth_size,
                                  device=device, precision=opts.precision)
        held_out = adapt_opts.held_out_points  # the tie points the check scores, adapt never sees

        # adapt learns from filtered depth maps: densify with the given weights first; the
        # densify stage then recomputes every map with the adapted weights
        def densify_for_adapt():
            res = _jsonable(densify(out, densify_options(opts, depth_size, opts.weights, device)))
            linked_tree(out / "dense" / "stereo", unadapted)  # kept for adapt_check
            res["tie_points"] = tie_point_agreement(out / "dense", held_out=held_out)
            return res

        before = stage(3, "densify_for_adapt", densify_for_adapt)
        weights = str(out / "adapt" / "weights.pt")
        stage(3, "adapt", lambda: adapt(out, Path(weights), adapt_opts))
    dens = stage(3, "densify", lambda: densify(out, densify_options(opts, depth_size, weights, device)))
    if opts.adapt_minutes:
        check = stage(3, "adapt_check", lambda: _adapt_check(out, before.get("tie_points"), unadapted, held_out))
        shutil.rmtree(unadapted, ignore_errors=True)
        if not check["kept"]:
            weights, dens = opts.weights, before
    fus = stage(4, "fuse", lambda: fuse(out, out / "fused.ply", opts.fusion), optional=True)
    mes = stage(5, "mesh", lambda: mesh(out, out / "mesh.ply", MeshOptions(method=opts.mesh_method,
                                                                         fusion=opts.fusion)), optional=True)
    dsm = stage(6, "dsm", lambda: make_dsm(out, out / "dsm.tif", DsmOptions(
        gsd=opts.dsm_gsd, points=out / "fused.ply" if fus else None, fusion=opts.fusion)), optional=True)
    progress.done = progress.total
    logger.info("[done] 100 % overall")
    return _finish(images, out, opts, device, sfm_res, dens, fus, mes, dsm, stages, georef, weights,
                   results.get("adapt_check"))


def _adapt_check(out: Path, before: dict, unadapted: Path, held_out: int | None = None) -> dict:
    """Keep the adapted depth maps only if they agree with the tie points at least as well as
    those of the weights adapt started from (``before``, ``tie_point_agreement`` of the maps
    saved in ``unadapted``); otherwise put those back. The tie points are no truth; the check
    scores only the ``held_out`` share adapt did not train on (``AdaptOptions.held_out_points``),
    so it does not lean towards keeping. On the two synthetic rigs it kept A's run (grid90 up,
    filled DSM down) and dropped B's (both down; bench/tie_point_depth.py, README)."""
    stereo = out / "dense" / "stereo"
    swap, old = stereo.with_name("stereo.unadapted"), stereo.with_name("stereo.adapted")
    if not stereo.exists() and swap.is_dir():  # a restore cut short: finish it
        swap.rename(stereo)
        shutil.rmtree(old, ignore_errors=True)
        return {"kept": False, "before": before, "after": None}
    after = tie_point_agreement(out / "dense", held_out=held_out)
    if before is None or not unadapted.is_dir() or before.get("held_out") != held_out:
        # a run begun before the check (or its held-out points) existed
        logger.warning("adapt kept unchecked: no maps from before adapt scored on the same tie points")
        return {"kept": True, "before": None, "after": after}
    kept = before["within"] is None or (after["within"] is not None and after["within"] >= before["within"])
    text = f"{_percent(after)} of the tie points within {100 * before['tolerance']:.1f} % of the depth, " \
           f"{_percent(before)} before"
    if kept:
        logger.info("adapt kept: %s", text)
    else:
        logger.warning("adapt dropped: its maps agree with the tie points worse than those it started from "
                       "(%s); fusing those instead", text)
        linked_tree(unadapted, swap)
        shutil.rmtree(old, ignore_errors=True)
        stereo.rename(old)
        swap.rename(stereo)
        shutil.rmtree(old)
    return {"kept": kept, "before": before, "after": after}


def _percent(agreement: dict | None) -> str:
    within = None if agreement is None else agreement["within"]
    return "n/a" if within is None else f"{100 * within:.2f} %"


def _finish(images, out, opts, device, sfm_res, dens, fus, mes, dsm, stages, georef, used_weights,
            adapt_check) -> dict:
    from .report import write_report
    from .workspace import open_workspace

    warnings = [f"skipped unreadable input {name}: {why}" for name, why in sfm_res.get("skipped", [])]
    warnings += [f"not registered by SfM: {n}" for n in sfm_res.get("unregistered", [])]
    warnings += [f"no source view with parallax, no depth map: {n}" for n in dens.get("no_sources", [])]
    warnings += [f"depth range borrowed from neighbours: {n}" for n in dens.get("fallback_ranges", [])]
    warnings += [f"{name}: {s['failed']}" for name, s in stages.items() if s.get("failed")]
    if adapt_check is not None and not adapt_check["kept"]:
        warnings.append("adapted weights dropped: their depth agreed with the tie points worse "
                        f"({_percent(adapt_check['after'])} against {_percent(adapt_check['before'])})")
    if not georef.get("crs"):
        warnings.append(f"not georeferenced ({georef.get('reason', 'no GPS or GCPs')}): products in the "
                        f"{georef.get('frame', 'colmap')} frame, no CRS")
    elif georef.get("tilt_sigma_deg", 0) > 0.5:
        warnings.append(f"uncertain vertical: tilt sigma {georef['tilt_sigma_deg']:.2f} deg")
    report = {
        "input": str(images.resolve()),
        "output": str(out.resolve()),
        "device": device,
        "weights": used_weights,
        "weights_sha256": weights_checksum(used_weights),
        "adapt_check": adapt_check,
        "options": _jsonable(opts),
        "stages": stages,
        "images": {"total": sfm_res["n_images"], "registered": sfm_res["n_registered"],
                   "unregistered": sfm_res["unregistered"], "skipped": sfm_res["skipped"]},
        "sfm": {"points": sfm_res["n_points"], "mean_reprojection_error_px": sfm_res["mean_reprojection_error_px"],
                "matcher": sfm_res["matcher"]},
        "georef": georef,
        "densify": {k: dens.get(k) for k in ("n_images", "mean_valid_photometric", "mean_valid_geometric",
                                             "seconds_per_image", "device")},
        "points": None if fus is None else fus["n_points"],
        "primary_points": None if fus is None else fus.get("n_primary"),
        "interpolated_points": None if fus is None else fus.get("n_interpolated"),
        "mesh": None if mes is None else {"vertices": mes["n_vertices"], "triangles": mes["n_triangles"],
                                          "method": mes["method"]},
        "dsm": None if dsm is None else {"crs": dsm["crs"], "frame": georef.get("frame", "crs"), "gsd_m": dsm["gsd"],
                                         "extent": dsm["bounds"], "shape": dsm["shape"],
                                         "completeness": dsm["completeness"], "filled_fraction": dsm["filled_fraction"],
                                         "supported_fraction": dsm.get("supported_fraction", 0.0)},
        "products": sorted(p for p in ("fused.ply", "fused.laz", "mesh.ply", "mesh.glb", "dsm.tif")
                           if (out / p).exists()),
        "warnings": warnings,
    }
    report["summary"] = {
        "registered images": f"{sfm_res['n_registered']} / {sfm_res['n_images']}",
        "reprojection error": f"{sfm_res['mean_reprojection_error_px']:.2f} px",
        "fused points": "n/a" if fus is None else fus["n_points"],
        "mesh triangles": "n/a" if mes is None else mes["n_triangles"],
        "DSM GSD": "n/a" if dsm is None else f"{dsm['gsd']:.3f} m",
        "DSM completeness": "n/a" if dsm is None else completeness_text(dsm),
        "CRS": georef.get("crs") or f"none ({georef.get('frame', 'colmap')} frame)",
        "georeferenced from": ", ".join(georef.get("sources_used", [])) or "n/a",
        "tilt uncertainty": "n/a" if georef.get("tilt_sigma_deg") is None else f"{georef['tilt_sigma_deg']:.3f} deg",
        "total time": f"{sum(s['seconds'] for s in stages.values()):.0f} s",
    }
    ws = open_workspace(out, "geometric")
    depth_maps = sorted((ws.dense / "stereo" / "depth_maps").glob("*.geometric.bin"))
    centres, registered = _camera_layout(out, georef)
    write_report(out, report, depth_maps=depth_maps,
                 hillshade=out / "dsm_hillshade.png" if dsm else None,
                 camera_centres=centres, camera_registered=registered)
    logger.info("made in %s:", out)
    for name in ("fused.ply", "fused.laz", "mesh.ply", "mesh.glb", "dsm.tif", "dsm_uncertainty.tif",
                 "dsm_hillshade.png", "report.html"):
        if (out / name).exists():
            logger.info("  %s", _file_summary(out / name))
    logger.info("  %s points, %s triangles, %s", report["summary"]["fused points"],
                report["summary"]["mesh triangles"], report["summary"]["total time"])
    return report


def _camera_layout(out: Path, georef: dict):
    """Camera centres in the DSM's CRS (local + offset) for the report's layout plot."""
    import numpy as np
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse"))
    offset = np.asarray(georef.get("offset") or [0, 0, 0], dtype=float)
    centres = [np.asarray(rec.image(i).projection_center()) + offset for i in sorted(rec.reg_image_ids())]
    return np.array(centres), [True] * len(centres)
