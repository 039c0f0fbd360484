"""Speed of the synthetic data generator: prints JSON.

Seconds per rendered view at 768x384 (WHU crops, GSD 0.1 m) and 1600x1200 (flight images,
80 m AGL), after a warm-up render (town mesh, textures and ray-casting scene are built once per
town and reported separately), plus the cost of one complete WHU scene written to disk and
the cross-view consistency of its ground-truth depths (median relative disagreement, and the
fraction of reference pixels over 1 %: occlusions).

    nice -n 10 .venv/bin/python bench/synth_speed.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from sdlmvs_colmap.synth import (FlightOptions, TownOptions, WhuOptions, aerial_camera, make_town,
                                 pinhole_K, render_view, write_whu_dataset)
from sdlmvs_colmap.io.whu import list_samples
from sdlmvs_colmap.synth.flight import focal_pixels
from sdlmvs_colmap.synth.whu_writer import reprojection_disagreement


def per_view(town, K, width, height, altitude, repeats):
    times = []
    for i in range(repeats):
        T = aerial_camera([10.0 * i, -5.0 * i, altitude], 37.0 * i)
        t = time.perf_counter()
        render_view(town, K, T, width, height, seed=i)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    t = time.perf_counter()
    town = make_town(0, TownOptions())
    t_town = time.perf_counter() - t
    t = time.perf_counter()
    render_view(town, pinhole_K(1500.0, 64, 32), aerial_camera([0, 0, 150.0], 0.0), 64, 32)
    t_warm = time.perf_counter() - t
    whu_K = pinhole_K(1500.0, 768, 384)
    flight_K = pinhole_K(focal_pixels(FlightOptions()), 1600, 1200)
    res = {
        "town_triangles": int(len(town.triangles)),
        "town_seconds": round(t_town, 3),
        "first_render_setup_seconds": round(t_warm, 3),
        "seconds_per_view_768x384": round(per_view(town, whu_K, 768, 384, 150.0, args.repeats), 3),
        "seconds_per_view_1600x1200": round(per_view(town, flight_K, 1600, 1200, 80.0, args.repeats), 3),
    }
    with tempfile.TemporaryDirectory() as tmp:
        opts = WhuOptions(samples_per_scene=4)
        t = time.perf_counter()
        write_whu_dataset(tmp, scenes=1, views=5, seed=0, options=opts)
        dt = time.perf_counter() - t
        rel = np.concatenate([reprojection_disagreement(s) for s in list_samples(tmp, n_views=5)])
    res["whu_gt_depth_median_rel_disagreement"] = float(f"{np.median(rel):.3g}")
    res["whu_gt_fraction_rel_disagreement_over_1pct"] = round(float(np.mean(rel > 0.01)), 4)
    res["whu_scene_4_samples_5_views_seconds"] = round(dt, 2)
    res["whu_seconds_per_written_view"] = round(dt / 20, 3)
    res["cpu_count"] = os.cpu_count()
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
