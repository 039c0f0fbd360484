"""Seconds of densify's photometric refinement per map, against an earlier refine.py.

    git show 7eaf375:sdlmvs_colmap/refine.py > /tmp/refine_7eaf375.py
    .venv/bin/python bench/refine_speed.py --work /tmp/e2e/A_rig --baseline /tmp/refine_7eaf375.py [--views 6]

WORK is a finished ``end_to_end.py --work`` folder. For ``--views`` of its photos (evenly
spread), ``refine_with_images`` runs on the stored photometric map and sigma with the same
inputs densify gives it (``refine_stored.view_inputs``), once with this checkout's
``sdlmvs_colmap.refine`` and once with the ``--baseline`` file (loaded on its own: it must
not import the package), alternately, on one OpenCV thread. Prints JSON: seconds per map
for both, their ratio (within one run: timings here move about 20 %), and the largest
depth difference between the two outputs.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--baseline", type=Path, required=True, help="an earlier refine.py")
    ap.add_argument("--views", type=int, default=6)
    args = ap.parse_args()

    import cv2
    import pycolmap

    from refine_stored import view_inputs

    from sdlmvs_colmap import refine
    from sdlmvs_colmap.workspace import open_workspace

    cv2.setNumThreads(1)
    pycolmap.logging.minloglevel = int(pycolmap.logging.WARNING)
    spec = importlib.util.spec_from_file_location("refine_baseline", args.baseline)
    baseline = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = baseline  # its dataclasses look their module up
    spec.loader.exec_module(baseline)
    meta = json.loads((args.work / "out" / "dense" / "stereo" / "densify.json").read_text())
    ws = open_workspace(args.work / "out", depth_type="photometric")
    views = {v.name: v for v in ws.views}
    names = list(meta["images"])
    names = [names[i] for i in np.linspace(0, len(names) - 1, min(args.views, len(names))).round().astype(int)]
    opts = refine.RefineOptions(**meta["refine"]) if meta.get("refine") else refine.RefineOptions()
    times = {"this": [], "baseline": []}
    diff = 0.0
    for name in names:
        depth = ws.read_depth(views[name])
        sigma = ws.read_sigma(views[name], depth.shape)
        inputs = view_inputs(ws, views, name, meta["images"][name]["sources"], depth.shape)
        outs = {}
        for key, mod in (("baseline", baseline), ("this", refine)):
            t = time.perf_counter()
            outs[key] = mod.refine_with_images(depth, sigma, *inputs, mod.RefineOptions(**vars(opts)))[0]
            times[key].append(time.perf_counter() - t)
        diff = max(diff, float(np.abs(outs["this"] - outs["baseline"]).max()))
    this, base = float(np.mean(times["this"])), float(np.mean(times["baseline"]))
    print(json.dumps({"work": str(args.work), "baseline": str(args.baseline), "maps": names,
                      "map_size": list(depth.shape), "seconds_per_map": {"this": this, "baseline": base},
                      "speedup": base / this, "max_abs_depth_diff_m": diff,
                      "per_map": times}, indent=1))


if __name__ == "__main__":
    main()
