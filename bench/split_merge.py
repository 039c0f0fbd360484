"""Split-merge vs one block on a synthetic flight: seam error, DSM accuracy, peak memory, time.

    nice -n 5 .venv/bin/python bench/split_merge.py --work DIR [--photos 120] [--split 40]
        [--size 640x480] [--views 3] [--seed 4343]

Writes a ``--photos`` synthetic flight (kept in --work for reruns), then runs
``sdlmvs reconstruct`` twice, each in its own subprocess (peak RSS = that run's own, from
wait4): once with ``--split N`` and once as one block. Scores both ``dsm.tif`` against the
generator's true DSM with eval-dsm over the inner footprint (GT cells seen by >= 3 photos,
2 m buffer), as bench/end_to_end.py does, and the split DSM against the one-block DSM.
Seam error: |dz| between neighbouring blocks' own DSMs where both measured a cell (their
overlap, before the merge), from OUT/blocks.json. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def run(cmd: list[str]) -> dict:
    """Run ``cmd``; wall seconds and the peak RSS of that process alone (MB = 2**20 bytes)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err_lines = []
    for line in proc.stderr:  # drain, so a chatty run never blocks on a full pipe
        err_lines.append(line)
        err_lines = err_lines[-50:]
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {''.join(err_lines[-5:])}")
    return {"seconds": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(usage.ru_maxrss / 1024)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--photos", type=int, default=120)
    ap.add_argument("--split", type=int, default=40)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--seed", type=int, default=4343)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--min-cover", type=int, default=3)
    ap.add_argument("--buffer", type=float, default=2.0)
    ap.add_argument("--reuse", action="store_true", help="score existing runs in --work instead of rerunning")
    ap.add_argument("--only", choices=("split", "single"), default=None,
                    help="make only this run (two shells can run both at once), then score what exists")
    ap.add_argument("--resume", action="store_true",
                    help="resume a killed run instead of --force (its seconds and peak then cover the rest only)")
    args = ap.parse_args()
    os.environ.setdefault("GLOG_minloglevel", "1")
    width, height = (int(v) for v in args.size.lower().split("x"))
    work = args.work
    flight = work / "flight"
    if not (flight / "truth.json").exists():
        from sdlmvs_colmap.synth import FlightOptions, write_flight

        write_flight(flight, FlightOptions(n_images=args.photos, width=width, height=height, seed=args.seed))

    common = ["--views", str(args.views), "--max-size", str(args.max_size), "--weights", args.weights]
    runs = {"split": work / "out_split", "single": work / "out_single"}
    timing = {}
    for name, out in runs.items():
        saved = work / f"timing_{name}.json"  # each run's own seconds and peak, kept for --reuse / --only
        if args.reuse or (args.only and args.only != name):
            timing[name] = json.loads(saved.read_text()) if saved.exists() else {"seconds": None, "peak_rss_mb": None}
            continue
        cmd = [sys.executable, "-m", "sdlmvs_colmap", "-q", "reconstruct", str(flight / "images"), "-o", str(out),
               *common] + ([] if args.resume else ["--force"]) + (["--split", str(args.split)] if name == "split" else [])
        timing[name] = {**run(cmd), "resumed": args.resume}
        saved.write_text(json.dumps(timing[name]))
    missing = [name for name, out in runs.items() if not (out / "report.json").exists()]

    from dsm_accuracy import inner_footprint_mask

    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    truth = json.loads((flight / "truth.json").read_text())
    mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", work / "inner_mask.tif", args.min_cover)
    result = {"photos": args.photos, "split": args.split, "size": [width, height], "max_size": args.max_size,
              "views": args.views, "weights": args.weights, "seed": args.seed, "runs": {}}
    keep = ("n_compared", "median_abs_dz", "rmse", "z68", "z90", "mean_dz", "completeness_1m")
    for name, out in runs.items():
        if name in missing:
            result["runs"][name] = {"missing": "not finished (run it with --only %s)" % name}
            continue
        report = json.loads((out / "report.json").read_text())
        ev = eval_dsm(out / "dsm.tif", flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
        result["runs"][name] = {
            **timing[name],
            "seconds_per_stage": {k: round(v["seconds"], 1) for k, v in report["stages"].items()},
            "registered": report["images"]["registered"], "points": report["points"],
            "dsm": {k: report["dsm"][k] for k in ("gsd_m", "shape", "completeness", "filled_fraction")},
            "dsm_vs_truth": {k: ev[k] for k in keep}}
    if "split" in missing:
        print(json.dumps(result, indent=2))
        return
    blocks = json.loads((runs["split"] / "blocks.json").read_text())
    result["blocks"] = [{"name": b["name"], "images": len(b["images"]), "core": len(b["core"]),
                         "registered": b["registered"],
                         "alignment_before_rms_m": b["alignment"].get("before", {}).get("rms_m"),
                         "alignment_after_rms_m": b["alignment"].get("after", {}).get("rms_m"),
                         "n_correspondences": b["alignment"].get("n_correspondences")} for b in blocks["blocks"]]
    result["seam"] = blocks["seams"]
    if "single" not in missing:
        vs = eval_dsm(runs["split"] / "dsm.tif", runs["single"] / "dsm.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
        result["split_vs_single"] = {k: vs[k] for k in keep}
    result["work"] = str(work)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
