"""densify on Ray: serial vs a local 2-worker cluster, a killed worker, and a scale-out model.

    nice -n 10 .venv/bin/python bench/scale_out.py --work /tmp/sdlmvs_scale [--images 12]

1. Renders a small synthetic flight (``write_flight``, seed 777) and makes a COLMAP dense
   workspace of it from the true cameras (sparse points from the true surface), then runs
   ``densify`` serially (torch's default threads, and 1 thread: the reference maps) and on a
   local Ray cluster with 2 workers x 1 thread; measures the time, the per-task round trip of
   Ray, the bytes moved per image (task messages; shared-filesystem reads and writes).
2. Runs Ray again and SIGKILLs one worker process as soon as the first depth map lands: the
   run must complete with maps identical to the reference.
3. Builds a cost model from those figures (per-image network and filter compute, per-task
   driver cost, worker start, I/O bytes, fusion as the serial merge) and
4. simulates a 2,000-photo survey on 1, 4, 16 and 64 nodes: wall time, scaling efficiency and
   what bounds it (compute, driver, shared I/O bandwidth, fixed costs, the serial merge),
   for one block (fusion on one machine) and for split-merge (``reconstruct --split``:
   blocks' fusion and tiles side by side as Ray tasks, then the one serial step, merging the
   tiles into one LAZ and one COG DSM). The per-image tile cost and the blocks' overlap come
   from ``bench/split_merge.py``'s JSON (``--split-json``); the LAZ merge per point and the
   raster merge per cell are measured here on this run's fused cloud.
``--model-from JSON`` reuses an earlier run's measurements and only redoes parts 3-4.
Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np

SEED = 777


def build_workspace(work: Path, n_images: int, width: int, height: int) -> Path:
    """``work/ws``: dense workspace of a rendered flight, true cameras, true-surface points."""
    from sdlmvs_colmap.sfm import reconstruction_from_poses
    from sdlmvs_colmap.synth import FlightOptions, flight_town, write_flight

    opts = FlightOptions(n_images=n_images, width=width, height=height, seed=SEED)
    flight = work / f"flight_{n_images}_{width}x{height}"
    if not (flight / "truth.json").exists():
        write_flight(flight, opts)
    truth = json.loads((flight / "truth.json").read_text())
    ws = work / "ws"
    if ws.exists():
        shutil.rmtree(ws)
    (ws / "dense" / "images").mkdir(parents=True)
    cams = []
    for im in truth["images"]:
        shutil.copy(flight / "images" / im["name"], ws / "dense" / "images" / im["name"])
        cams.append({k: im[k] for k in ("name", "K", "cam_from_world", "width", "height")})
    x0, y0, x1, y1 = truth["dsm_bounds_local"]
    cell = 1.0
    z = flight_town(opts).dsm(x0, y0, x1, y1, cell)
    rng = np.random.default_rng(SEED)
    r, c = rng.integers(0, z.shape[0], 4000), rng.integers(0, z.shape[1], 4000)
    pts = np.c_[x0 + (c + 0.5) * cell, y1 - (r + 0.5) * cell, z[r, c]]  # north-up rows
    (ws / "dense" / "sparse").mkdir()
    reconstruction_from_poses(cams, pts[np.isfinite(pts).all(1)]).write(ws / "dense" / "sparse")
    return ws


def maps(ws: Path) -> dict[str, bytes]:
    stereo = ws / "dense" / "stereo"
    return {str(p.relative_to(stereo)): p.read_bytes() for p in sorted(stereo.rglob("*.bin"))}


def fresh_copy(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("stereo"))
    return dst


class Timed:
    """Wraps distributed.connect / start_workers / run_tasks to split a Ray run into its parts."""

    def __init__(self):
        from sdlmvs_colmap import distributed

        self.mod, self.t = distributed, {}
        self.orig = {n: getattr(distributed, n) for n in ("connect", "start_workers", "run_tasks")}
        for name, fn in self.orig.items():
            setattr(distributed, name, self._wrap(name, fn))

    def _wrap(self, name, fn):
        def inner(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.t.setdefault(name, []).append(time.perf_counter() - t)
        return inner

    def restore(self):
        for name, fn in self.orig.items():
            setattr(self.mod, name, fn)


def densify_run(ws: Path, ray: str | None, opts_kw: dict, threads: int | None = None) -> dict:
    import torch

    from sdlmvs_colmap.densify import DensifyOptions, densify

    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    timed = Timed() if ray else None
    t = time.perf_counter()
    try:
        res = densify(ws, DensifyOptions(ray=ray, **opts_kw))
    finally:
        torch.set_num_threads(old)
        if timed:
            timed.restore()
    out = {"seconds": time.perf_counter() - t, "seconds_per_image_network": res.seconds_per_image,
           "images": len(res.computed)}
    if timed:
        out["phases"] = {k: [round(x, 3) for x in v] for k, v in timed.t.items()}
    return out


def kill_first_worker_when(ws: Path, log: dict) -> threading.Thread:
    """SIGKILL one Ray worker process once the first photometric depth map exists."""
    import psutil

    def watch():
        dm = ws / "dense" / "stereo" / "depth_maps"
        deadline = time.time() + 300
        while time.time() < deadline:
            if dm.is_dir() and any(dm.glob("*.photometric.bin")):
                for p in psutil.process_iter(["pid", "cmdline"]):
                    if "ray::_Worker" in " ".join(p.info["cmdline"] or []):
                        os.kill(p.info["pid"], signal.SIGKILL)
                        log.update(killed_pid=p.info["pid"], at_maps=len(list(dm.glob("*.photometric.bin"))))
                        return
            time.sleep(0.05)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    return th


def worker_start(weights: str) -> float:
    """Seconds from asking for a Ray actor to its network being loaded (process, torch, weights)."""
    import ray

    @ray.remote(num_cpus=1)
    class Loader:
        def load(self, weights):
            from sdlmvs_colmap.model import load_model

            load_model(weights)

    t = time.perf_counter()
    a = Loader.remote()
    ray.get(a.load.remote(weights))
    seconds = time.perf_counter() - t
    ray.kill(a)
    return seconds


def task_round_trip(n: int = 200) -> dict:
    """Driver-side cost of one Ray actor call carrying densify's messages (local cluster)."""
    import ray

    @ray.remote(num_cpus=1)
    class Echo:
        def run(self, method, name):
            return {"size": (384, 288), "seconds": 1.0}

    a = Echo.remote()
    ray.get(a.run.remote("depth", "warm"))
    t = time.perf_counter()
    for i in range(n):
        ray.get(a.run.remote("depth", f"IMG_{i:04d}.JPG"))
    sequential = (time.perf_counter() - t) / n
    t = time.perf_counter()
    ray.get([a.run.remote("depth", f"IMG_{i:04d}.JPG") for i in range(n)])
    pipelined = (time.perf_counter() - t) / n
    ray.kill(a)
    return {"round_trip_s": sequential, "driver_s_per_task_pipelined": pipelined}


def io_per_image(ws: Path, views: int) -> dict:
    """Shared-filesystem bytes per image: reads and writes of the network and filter tasks."""
    dense = ws / "dense"
    img = np.mean([p.stat().st_size for p in (dense / "images").iterdir()])
    st = dense / "stereo"
    per = lambda pat: np.mean([p.stat().st_size for p in st.glob(pat)])  # noqa: E731
    photometric = (per("depth_maps/*.photometric.bin") + per("normal_maps/*.photometric.bin")
                   + per("confidence_maps/*.bin") + per("sigma_maps/*.bin"))
    geometric = per("depth_maps/*.geometric.bin") + per("normal_maps/*.geometric.bin")
    depth = per("depth_maps/*.photometric.bin")
    net_read, filt_read = views * img, views * depth  # reference + sources
    return {"network_read": float(net_read), "network_write": float(photometric),
            "filter_read": float(filt_read), "filter_write": float(geometric),
            "total": float(net_read + photometric + filt_read + geometric),
            "maps_if_sent_back": float(photometric + geometric)}


def simulate(m: dict, n_images: int, nodes: list[int], workers_per_node: int, bandwidth: float,
             pixel_scale: float) -> dict:
    """Wall time of densify (+ fusion, the serial merge) for ``n_images`` on each node count.

    The filter of an image runs as soon as its depth maps exist, so both tasks share one pool:
    densify takes the slowest of the workers' compute (whole waves of depth + filter tasks),
    the driver handing out tasks one at a time, and the shared filesystem's aggregate
    bandwidth; plus the workers' start (network load) once, the driver's own serial work per
    image (sparse model, view selection, records) and the last filter as the tail. Fusion then
    runs on one machine. Compute and I/O scale with ``pixel_scale`` (map pixels relative to the
    measured ones); the driver's per-task cost does not.
    """
    t_d, t_f = m["depth_s"] * pixel_scale, m["filter_s"] * pixel_scale
    io = m["io"]["total"] * pixel_scale
    rows = []
    for n in nodes:
        w = n * workers_per_node
        bounds = {"compute": math.ceil(n_images / w) * (t_d + t_f),
                  "driver": 2 * n_images * m["driver_s_per_task"], "io": n_images * io / bandwidth}
        limit = max(bounds, key=bounds.get)
        fixed = m["worker_start_s"] + n_images * m["driver_fixed_s_per_image"] + t_f
        densify_s = bounds[limit] + fixed
        merge_s = n_images * m["merge_s_per_image"] * pixel_scale
        rows.append({"nodes": n, "workers": w, "densify_s": round(densify_s, 1), "bound": limit,
                     **{f"{k}_s": round(v, 1) for k, v in bounds.items()}, "fixed_s": round(fixed, 1),
                     "merge_s": round(merge_s, 1), "total_s": round(densify_s + merge_s, 1)})
    for r in rows:
        k = r["nodes"] / rows[0]["nodes"]
        r["efficiency_densify"] = round(rows[0]["densify_s"] / (k * r["densify_s"]), 3)
        r["efficiency_with_merge"] = round(rows[0]["total_s"] / (k * r["total_s"]), 3)
    return {"rows": rows}


def simulate_split(m: dict, sm: dict, n_images: int, nodes: list[int], block: int, fusions_per_node: int,
                   pixel_scale: float, densify_rows: list[dict]) -> dict:
    """Split-merge of the survey: densify as in :func:`simulate`; the blocks' fusion and tiles
    as Ray tasks (``fusions_per_node`` at once per node, whole waves), then the serial merge.

    ``sm``: per-image figures from a split-merge run, at its own map size (scaled by
    ``sm["pixel_scale"]`` to the survey's): tile seconds per block image, the blocks' overlap
    (block images per photo), points per photo; the merge costs come from ``m``.
    """
    n_blocks = math.ceil(n_images / block)
    block_images = block * sm["overlap"]
    per_block = block_images * (m["merge_s_per_image"] * pixel_scale + sm["tile_s_per_block_image"] * sm["pixel_scale"])
    points = n_images * sm["points_per_photo"] * sm["pixel_scale"]
    cells = n_images * sm["cells_per_photo"] * sm["pixel_scale"]  # the DSM cell follows the map GSD
    cog_s = cells * m["raster_merge_s_per_cell"]
    rows = []
    for n, d in zip(nodes, densify_rows):
        products = math.ceil(n_blocks / (n * fusions_per_node)) * per_block
        for merged_laz in (True, False):  # reconstruct --split N [--no-merged-laz]
            merge_s = cog_s + (points * m["laz_merge_s_per_point"] if merged_laz else 0.0)
            rows.append({"nodes": n, "merged_laz": merged_laz, "densify_s": d["densify_s"], "blocks": n_blocks,
                         "block_products_s": round(products, 1), "merge_s": round(merge_s, 1),
                         "total_s": round(d["densify_s"] + products + merge_s, 1)})
    for r in rows:
        first = next(q for q in rows if q["merged_laz"] == r["merged_laz"])
        k = r["nodes"] / first["nodes"]
        r["efficiency_with_merge"] = round(first["total_s"] / (k * r["total_s"]), 3)
        r["serial_merge_share"] = round(r["merge_s"] / r["total_s"], 3)
    return {"block": block, "fusions_per_node": fusions_per_node, "merge_points": round(points),
            "merge_cells": round(cells), "rows": rows}


def merge_costs(ws: Path, work: Path) -> dict:
    """Seconds per point of merging LAZ tiles (``split.merge_laz``) and per cell of merging
    DSM tiles (``split.merge_rasters``), on this run's own fused cloud cut into two tiles."""
    import rasterio
    from rasterio.transform import from_origin

    from sdlmvs_colmap.fusion import fuse_points, write_laz
    from sdlmvs_colmap.georef import Georef
    from sdlmvs_colmap.split import merge_laz, merge_rasters

    pts = fuse_points(ws)
    georef = Georef(crs="EPSG:32632", offset=[465000, 5246000, 400], method="bench")
    tiles = work / "merge_tiles"
    tiles.mkdir(parents=True, exist_ok=True)
    half = pts.xyz[:, 0] < np.median(pts.xyz[:, 0])
    laz = [write_laz(pts.subset(k), tiles / f"t{i}.laz", georef) for i, k in enumerate((half, ~half))]
    t = time.perf_counter()
    n = merge_laz(laz, work / "merged.laz")
    laz_s = (time.perf_counter() - t) / n
    side, rasters = 2000, []
    for i in range(2):
        p = tiles / f"t{i}.tif"
        with rasterio.open(p, "w", driver="GTiff", width=side, height=side, count=1, dtype="float32",
                           crs="EPSG:32632", nodata=-9999.0, tiled=True,
                           transform=from_origin(465000 + i * side * 0.1, 5246200, 0.1, 0.1)) as ds:
            ds.write(np.random.default_rng(i).normal(0, 1, (1, side, side)).astype(np.float32))
        rasters.append(p)
    t = time.perf_counter()
    merge_rasters(rasters, work / "merged.tif", -9999.0)
    return {"laz_merge_s_per_point": laz_s, "raster_merge_s_per_cell": (time.perf_counter() - t) / (2 * side * side),
            "points": n}


def split_figures(path: Path, survey_size: int) -> dict | None:
    """Per-image figures of a ``bench/split_merge.py`` run (its JSON), None when absent."""
    if not path.exists():
        return None
    d = json.loads(path.read_text())
    run = d["runs"]["split"]
    block_images = sum(b["images"] for b in d["blocks"])
    return {"source": str(path), "overlap": block_images / d["photos"],
            "tile_s_per_block_image": run["seconds_per_stage"]["tiles"] / block_images,
            "points_per_photo": run["points"] / d["photos"],
            "cells_per_photo": run["dsm"]["shape"][0] * run["dsm"]["shape"][1] / d["photos"],
            "pixel_scale": (survey_size / d["max_size"]) ** 2, "measured_at_max_size": d["max_size"]}


def report_survey(out: dict, model: dict, args) -> None:
    scale = (args.survey_size / model["measured_at_max_size"]) ** 2
    sim = simulate(model, args.survey_images, args.nodes, args.workers_per_node, args.bandwidth, scale)
    rows = sim["rows"]
    last_ok = max((r["nodes"] for r in rows if r["efficiency_densify"] >= 0.9), default=None)
    out["survey"] = {"images": args.survey_images, "workers_per_node": args.workers_per_node,
                     "bandwidth_bytes_s": args.bandwidth, "map_size": args.survey_size,
                     "pixel_scale": scale, **sim,
                     "densify_efficiency_ge_0.9_up_to_nodes": last_ok,
                     "bottlenecks": [f"{r['nodes']} nodes: densify bound by {r['bound']}"
                                     for r in rows if r["bound"] != "compute"]
                     + [f"{r['nodes']} nodes: fixed costs (worker start, driver) are "
                        f"{100 * r['fixed_s'] / r['densify_s']:.0f}% of densify" for r in rows
                        if r["fixed_s"] > 0.1 * r["densify_s"]]
                     + [f"{r['nodes']} nodes: serial fusion is {100 * r['merge_s'] / r['total_s']:.0f}% of the "
                        "total" for r in rows if r["merge_s"] > 0.25 * r["total_s"]]}
    sm = split_figures(args.split_json, args.survey_size)
    if sm is None or "laz_merge_s_per_point" not in model:
        out["survey_split"] = {"skipped": f"no {args.split_json} or no merge costs in the model"}
        return
    split = simulate_split(model, sm, args.survey_images, args.nodes, args.split, args.fusions_per_node, scale, rows)
    out["survey_split"] = {"figures": sm, **split, "bottlenecks": [
        f"{r['nodes']} nodes{'' if r['merged_laz'] else ', --no-merged-laz'}: the serial tile merge "
        f"({'one LAZ and ' if r['merged_laz'] else ''}one COG) is {100 * r['serial_merge_share']:.0f}% of the total"
        for r in split["rows"] if r["serial_merge_share"] > 0.25] + [
        f"{r['nodes']} nodes{'' if r['merged_laz'] else ', --no-merged-laz'}: the blocks' fusion is "
        f"{100 * r['block_products_s'] / r['total_s']:.0f}% of the total ({r['blocks']} blocks, fewer than "
        "the fusion slots)" for r in split["rows"] if r["blocks"] < r["nodes"] * args.fusions_per_node
        and r["block_products_s"] > 0.25 * r["total_s"]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--photo", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--max-size", type=int, default=384, help="densify's network input (long side)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--survey-images", type=int, default=2000)
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--workers-per-node", type=int, default=8, help="one per core of a modelled node")
    ap.add_argument("--bandwidth", type=float, default=1.0e9, help="shared filesystem, bytes/s aggregate")
    ap.add_argument("--survey-size", type=int, default=800, help="map long side in the survey (CPU default)")
    ap.add_argument("--split", type=int, default=40, help="photos per block in the split-merge survey")
    ap.add_argument("--fusions-per-node", type=int, default=4, help="block fusions at once per node (memory)")
    ap.add_argument("--split-json", type=Path, default=Path("docs/results/split_merge.json"))
    ap.add_argument("--model-from", type=Path, default=None,
                    help="an earlier run's JSON: keep its measurements (parts 1-3), redo the survey")
    args = ap.parse_args()
    if args.model_from is not None:
        out = json.loads(args.model_from.read_text())
        if "laz_merge_s_per_point" not in out["cost_model"]:  # measured after that run: measure here
            ws = args.work / "serial1"
            if not (ws / "dense" / "stereo").exists():
                w = out["workspace"]
                src = build_workspace(args.work, w["images"], *w["photo"])
                densify_run(fresh_copy(src, ws), None, dict(views=w["views"], max_size=w["max_size"],
                                                            weights=w["weights"], device="cpu"), threads=1)
            out["cost_model"].update(merge_costs(ws, args.work))
        report_survey(out, out["cost_model"], args)
        print(json.dumps(out, indent=1))
        return
    os.environ.setdefault("GLOG_minloglevel", "1")
    import torch

    from sdlmvs_colmap.distributed import connect

    args.work.mkdir(parents=True, exist_ok=True)
    src = build_workspace(args.work, args.images, *args.photo)
    kw = dict(views=args.views, max_size=args.max_size, weights=args.weights, device="cpu")
    out = {"workspace": {"images": args.images, "photo": list(args.photo), "max_size": args.max_size,
                         "views": args.views, "weights": args.weights, "cpus": os.cpu_count(),
                         "torch_threads_default": torch.get_num_threads()}}

    serial = densify_run(fresh_copy(src, args.work / "serial"), None, kw)
    ref_ws = fresh_copy(src, args.work / "serial1")
    serial1 = densify_run(ref_ws, None, kw, threads=1)
    ref = maps(ref_ws)

    t = time.perf_counter()
    connect("local", num_cpus=2)  # loopback only; reused by both Ray runs, timed on its own
    ray_start = time.perf_counter() - t
    ray_ws = fresh_copy(src, args.work / "ray")
    on_ray = densify_run(ray_ws, "local", kw)
    got = maps(ray_ws)
    rt = task_round_trip()
    start_s = worker_start(args.weights)

    kill_ws = fresh_copy(src, args.work / "kill")
    log: dict = {}
    watcher = kill_first_worker_when(kill_ws, log)
    try:
        killed = densify_run(kill_ws, "local", kw)
        killed_ok = maps(kill_ws) == ref
        error = None
    except Exception as e:  # reported, not raised: the JSON says what happened
        killed, killed_ok, error = None, False, f"{type(e).__name__}: {e}"
    watcher.join(timeout=1)
    import ray

    ray.shutdown()

    # serial fusion of the reference maps: the merge step that stays on one machine
    from sdlmvs_colmap.fusion import fuse_points

    t = time.perf_counter()
    fuse_points(ref_ws)
    merge = time.perf_counter() - t
    tasks = on_ray["phases"]["run_tasks"][0]
    # the driver's own work (model, view selection, densify.json): what the Ray run spent outside
    # its tasks; the serial run's compute is the rest of its time
    driver_fixed = on_ray["seconds"] - tasks - sum(on_ray["phases"]["start_workers"])
    serial_compute = serial1["seconds"] - driver_fixed
    depth_s = on_ray["seconds_per_image_network"]  # as the workers ran it, both cores busy
    filter_s = max(0.0, (serial_compute - serial1["seconds_per_image_network"] * args.images) / args.images)
    job_bytes = len(pickle.dumps(("depth", "IMG_0001.JPG"))) + len(pickle.dumps({"size": (384, 288), "seconds": 1.0}))
    io = io_per_image(ref_ws, args.views)
    out["serial"] = {"default_threads": serial, "one_thread": serial1}
    out["ray_2_workers"] = {
        **on_ray, "ray_start_s": ray_start, "maps_identical_to_one_thread_serial": got == ref,
        "ratio_to_serial_default_threads": on_ray["seconds"] / serial["seconds"],
        "ratio_to_serial_one_thread": on_ray["seconds"] / serial1["seconds"],
        "ratio_incl_ray_start": (on_ray["seconds"] + ray_start) / serial["seconds"],
        "task_round_trip": rt,
        # Ray's own cost per task (driver + round trip), and what two workers on two shared
        # cores spent per task beyond the one-thread serial compute (their start excluded)
        "per_task_overhead_s": rt["round_trip_s"],
        "worker_seconds_beyond_serial_per_task": (2 * tasks - 2 * start_s - serial_compute) / (2 * args.images),
        "worker_start_s": start_s, "driver_fixed_s": driver_fixed,
        "bytes_per_image": {"task_messages": job_bytes, "shared_fs": io}}
    out["kill_test"] = {"run": killed, "kill": log, "completed": killed is not None,
                        "maps_identical": killed_ok, "error": error}
    model = {"depth_s": depth_s, "filter_s": filter_s,
             "driver_s_per_task": rt["driver_s_per_task_pipelined"], "worker_start_s": start_s,
             "driver_fixed_s_per_image": driver_fixed / args.images, "io": io, "merge_s_per_image": merge / args.images,
             "measured_at_max_size": args.max_size}
    model.update(merge_costs(ref_ws, args.work))
    out["cost_model"] = model
    report_survey(out, model, args)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
