"""Bench helper: start a reconstruct run from another run's SfM and undistortion."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

DENSE_STAGES = ("adapt", "densify", "fuse", "mesh", "dsm")


def densify_options_of(meta: dict, **changes):
    """The ``DensifyOptions`` a finished run's ``stereo/densify.json`` (``meta``) records, with
    ``changes``. Absent keys mean what densify leaves out: fp32, no filter_seeing, no
    refinement. Densify run with these on a copy of the run refilters and reuses every map."""
    import dataclasses

    from sdlmvs_colmap.densify import DensifyOptions
    from sdlmvs_colmap.refine import RefineOptions
    from sdlmvs_colmap.views import ViewOptions

    opts = DensifyOptions(
        views=meta["views"], max_size=meta["max_size"], weights=meta["weights"],
        refine=None if meta.get("refine") is None else RefineOptions(**meta["refine"]),
        precision=meta.get("precision", "fp32"), min_consistent=meta["min_consistent"],
        max_reproj_px=meta["max_reproj_px"], max_rel_depth=meta["max_rel_depth"],
        filter_seeing=bool(meta.get("filter_seeing")), view_options=ViewOptions(slab=meta.get("slab", True)))
    return dataclasses.replace(opts, **changes)


def option_changes(sets: list[str], cls) -> dict:
    """``--set FIELD=VALUE`` items as changes to the dataclass ``cls``: none, true / false, a
    number (int for int fields, else float), or the text itself for str fields. Exits with one
    line on an unknown field."""
    import dataclasses

    fields = {f.name: str(f.type) for f in dataclasses.fields(cls)}
    changes = {}
    for item in sets:
        key, _, value = item.partition("=")
        if key not in fields:
            raise SystemExit(f"--set {item}: {cls.__name__} has no field {key!r}")
        v = value.lower()
        integer = "int" in fields[key] and "float" not in fields[key]
        changes[key] = None if v == "none" else v == "true" if v in ("true", "false") else \
            value if fields[key] == "str" else int(value) if integer else float(value)
    return changes


def linked_copy(work: Path, out: Path) -> dict:
    """``out``: a hard-linked copy of the finished run ``work``'s ``out/`` with ``flight/``
    linked. Densify and adapt replace files atomically, so ``work`` stays as it is. Returns
    the run's ``densify.json``."""
    from sdlmvs_colmap.atomic import linked_tree

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "flight").symlink_to((work / "flight").resolve())
    linked_tree(work / "out", out / "out")
    return json.loads((work / "out" / "dense" / "stereo" / "densify.json").read_text())


def copy_sparse_run(src: Path, dst: Path) -> None:
    """Copy the finished run ``src`` to ``dst`` without its dense products, so a rerun of
    ``reconstruct`` (same photos) resumes after undistort: same poses, new dense step."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True, ignore=shutil.ignore_patterns("stereo", "adapt", "fused.*", "mesh.*",
                                                                            "dsm*", "report.*"))
    for stage in DENSE_STAGES:
        (dst / ".sdlmvs" / f"{stage}.json").unlink(missing_ok=True)


def truth_sparse_run(src: Path, flight: Path, dst: Path) -> dict:
    """``dst``: the SfM workspace of the finished run ``src`` with its model replaced by the
    flight's **true cameras** (the yardsticks' "SfM aligned to the true cameras"), so the
    dense step is measured on its own. Tie points are ``src``'s own verified matches
    triangulated with the true poses (COLMAP's point triangulator; matches that disagree
    with the true geometry are rejected by reprojection error). ``georef.json`` is the
    truth's UTM frame; a rerun of ``reconstruct`` resumes at undistort."""
    import dataclasses
    import json

    import numpy as np
    import pycolmap

    from sdlmvs_colmap import __version__
    from sdlmvs_colmap.georef import Georef, utm_epsg, write_georef
    from sdlmvs_colmap.geometry import centre_to_colmap_K
    from sdlmvs_colmap.sfm import write_model

    truth = json.loads((flight / "truth.json").read_text())
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    shutil.copy2(src / "database.db", dst / "database.db")
    shutil.copytree(src / "images", dst / "images", symlinks=True)
    db = pycolmap.Database.open(dst / "database.db")
    ids = {im.name: im.image_id for im in db.read_all_images()}
    db.close()
    cams = sorted(truth["images"], key=lambda c: ids[c["name"]])
    if [ids[c["name"]] for c in cams] != list(range(1, len(cams) + 1)):
        raise SystemExit("the database's image ids are not 1..N")
    if any(not np.allclose(c["K"], cams[0]["K"]) for c in cams):
        raise SystemExit("the flight's cameras differ: one shared camera expected")
    # one camera, as in the database (SfM's extraction made one per camera group)
    K = centre_to_colmap_K(np.asarray(cams[0]["K"], float))
    if not np.isclose(K[0, 0], K[1, 1]):
        raise SystemExit("square pixels expected (the database's camera is SIMPLE_RADIAL)")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", float(K[0, 0]), cams[0]["width"],
                                                 cams[0]["height"])
    cam.params = [K[0, 0], K[0, 2], K[1, 2], 0.0]  # the synthetic lens is distortion-free
    rec.add_camera_with_trivial_rig(cam)
    for c in cams:
        T = np.asarray(c["cam_from_world"], float)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=c["name"], camera_id=1, image_id=ids[c["name"]]),
                                         pycolmap.Rigid3d(T[:3, :4]))
    tmp = dst / ".triangulate"
    tmp.mkdir()
    rec = pycolmap.triangulate_points(rec, dst / "database.db", dst / "images", tmp)
    shutil.rmtree(tmp)
    write_model(rec, dst / "sparse")
    lat, lon = truth["origin"]
    epsg = truth.get("epsg") or utm_epsg(lat, lon)
    georef = Georef(crs=f"EPSG:{epsg}", offset=[int(v) for v in truth["offset"]], method="true-cameras",
                    residual_m=0.0, details={"frame": "crs", "reason": "bench: the flight's true cameras"})
    write_georef(dst / "georef.json", georef)
    # what reconstruct's sfm stage records (sfm.SfmResult), so the later stages and the report run as usual
    summary = {"sparse": str(dst / "sparse"), "georef": dataclasses.asdict(georef), "n_images": len(cams),
               "n_registered": rec.num_reg_images(), "unregistered": [], "skipped": [],
               "n_points": rec.num_points3D(), "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
               "matcher": "truth", "seconds": {}, "focal_change_pct": 0.0, "poses": "truth"}
    (dst / ".sdlmvs").mkdir()
    # the run's project record, as reconstruct writes it
    (dst / ".sdlmvs" / "project.json").write_text(json.dumps(
        {"images": str((flight / "images").resolve()), "version": __version__}))
    (dst / ".sdlmvs" / "sfm.json").write_text(json.dumps(summary))
    (dst / "sfm.json").write_text(json.dumps(summary, indent=2))
    return summary
