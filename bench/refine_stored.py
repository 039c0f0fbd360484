"""Densify's photometric refinement applied to a finished run's stored network maps.

    nice -n 5 .venv/bin/python bench/refine_stored.py --work /tmp/e2e/A_rig --out /tmp/e2e/A_rig_refined
        [--hypotheses 9] [--sigmas 2] [--window 7] [--min-zncc 0.3] [--top-k 2]

WORK is an ``end_to_end.py --work`` folder densified *without* refinement (``out/dense/stereo/
densify.json`` has ``"refine": null`` or none). OUT gets a copy of its workspace in which every photometric
map is refined as ``densify`` with ``DensifyOptions.refine`` would have refined it
(``refine.refine_with_images`` on the images resized to the map's size), then
the product's ``densify`` rebuilds the geometric maps from them (no network runs: the
settings match, so it only refilters); ``flight/`` and the inner mask are linked. So OUT
scores with ``workspace_depth.py``, ``fusion_tolerance.py`` and ``end_to_end.py --from`` like
any run, and the network's cost is not paid twice. Prints JSON: per photo the fraction of
pixels moved and the seconds taken, and the refilter's kept fractions.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np


def view_inputs(ws, views: dict, name: str, sources: list[str], shape: tuple[int, int]):
    """RGB images, pixel-centre K and cam_from_world of ``name`` and its sources at a map's
    (h, w), as densify hands them to ``refine.refine_with_images``."""
    h, w = shape
    group = [views[name]] + [views[s] for s in sources]
    return ([ws.read_image(g, (h, w)) for g in group], [g.K_at(w, h) for g in group],
            [g.cam_from_world for g in group])


def main() -> None:
    from sdlmvs_colmap.refine import RefineOptions

    d = RefineOptions()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    for f in dataclasses.fields(RefineOptions):
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name))
    args = ap.parse_args()
    opts = RefineOptions(**{f.name: getattr(args, f.name) for f in dataclasses.fields(RefineOptions)})

    import pycolmap

    from _reuse import densify_options_of

    from sdlmvs_colmap.densify import densify, normals_from_depth
    from sdlmvs_colmap.io.colmap_bin import write_array
    from sdlmvs_colmap.refine import refine_with_images
    from sdlmvs_colmap.workspace import open_workspace

    pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    src = args.work / "out" / "dense" / "stereo" / "densify.json"
    meta = json.loads(src.read_text())
    if meta.get("refine"):
        raise SystemExit(f"{src}: already refined")
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    for entry in args.work.iterdir():
        if entry.name not in ("out", "fusion_tolerance"):
            (args.out / entry.name).symlink_to(entry.resolve())
    shutil.copytree(args.work / "out", args.out / "out", symlinks=True)
    ws = open_workspace(args.out / "out", depth_type="photometric")
    views = {v.name: v for v in ws.views}
    rows = {}
    for name, info in meta["images"].items():
        v = views[name]
        depth = ws.read_depth(v)
        h, w = depth.shape
        t = time.perf_counter()
        refined, moved = refine_with_images(depth, ws.read_sigma(v, depth.shape),
                                            *view_inputs(ws, views, name, info["sources"], (h, w)), opts)
        rows[name] = {"moved": float(moved.mean()), "seconds": time.perf_counter() - t}
        K = v.K_at(w, h)
        write_array(ws.stereo / "normal_maps" / f"{name}.photometric.bin", normals_from_depth(refined, K))
        write_array(ws.depth_path(v), refined)
        for kind in ("depth_maps", "normal_maps"):
            (ws.stereo / kind / f"{name}.geometric.bin").unlink(missing_ok=True)
    meta["refine"] = dataclasses.asdict(opts)
    (ws.stereo / "densify.json").write_text(json.dumps(meta, indent=2))
    res = densify(args.out / "out", densify_options_of(meta, refine=opts))
    if res.computed:
        raise SystemExit(f"densify recomputed {len(res.computed)} maps: the settings did not match")
    print(json.dumps({"work": str(args.work), "out": str(args.out), "refine": dataclasses.asdict(opts),
                      "moved": float(np.mean([r["moved"] for r in rows.values()])),
                      "seconds_per_map": float(np.mean([r["seconds"] for r in rows.values()])),
                      "valid_photometric": res.mean_valid_photometric, "valid_geometric": res.mean_valid_geometric,
                      "per_photo": rows}, indent=1))


if __name__ == "__main__":
    main()
