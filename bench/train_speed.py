"""Speed of one training step (forward, loss, backward, Adam) in fp32 and bf16: prints JSON.

The steps are the recipe's (``train.train_step``, 256 x 128 crops, 3-5 views, the stage-2/3
augmentations plus ``--randomize``) on a small synthetic WHU set written to a temporary
folder (or ``--data``). fp32 and bf16 steps alternate on the same samples, so load from
other processes hits both alike; per precision the median wall and CPU (process) seconds
per step are reported, plus the data loading time per item, steps per hour (wall step +
data, and from CPU times: what an otherwise idle core gives) and the top operators of one
profiled step (self CPU time; one step, so noisy on a loaded machine).

    nice -n 10 .venv/bin/python bench/train_speed.py [--weights default baseline] [--steps 8]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _batch(item: dict) -> dict:
    return {k: v[None] if torch.is_tensor(v) else [v] for k, v in item.items()}


def top_ops(prof, steps: int, n: int) -> list[dict]:
    rows = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: -e.self_cpu_time_total)[:n]
    return [{"op": e.key, "shapes": str(e.input_shapes)[:80], "calls": e.count // steps,
             "self_ms_per_step": round(e.self_cpu_time_total / 1e3 / steps, 1)} for e in rows]


def bench_model(weights: str, data: Path, args) -> dict:
    from torch.profiler import ProfilerActivity, profile

    from sdlmvs_colmap.model import load_model
    from sdlmvs_colmap.model.data import DataOptions, WhuDataset
    from sdlmvs_colmap.train import train_step

    device = torch.device("cpu")
    dataset = WhuDataset(data, DataOptions(args.views, tuple(args.crop), True, True, 0, min_views=args.min_views,
                                           scale_range=(0.5, 1.0), colmap_range_prob=0.5,
                                           randomize=args.randomize))
    t, c = time.perf_counter(), time.process_time()
    items = [_batch(dataset[i % len(dataset)]) for i in range(args.steps + args.warmup)]
    data_s = (time.perf_counter() - t) / len(items)
    data_cpu = (time.process_time() - c) / len(items)
    result = {"data_s_per_item": round(data_s, 4), "data_cpu_s_per_item": round(data_cpu, 4)}
    models, optims = {}, {}
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    for precision in args.precisions:
        model = load_model(weights).train()
        models[precision] = model
        optims[precision] = torch.optim.Adam(model.parameters(), lr=1e-5)
    times = {p: [] for p in args.precisions}
    for i, b in enumerate(items):
        for precision in args.precisions:
            w, c = time.perf_counter(), time.process_time()
            train_step(models[precision], optims[precision], scaler, b, device, precision)
            if i >= args.warmup:
                times[precision].append((time.perf_counter() - w, time.process_time() - c))
    for precision in args.precisions:
        wall, cpu = np.median(np.array(times[precision]), axis=0)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            train_step(models[precision], optims[precision], scaler, items[0], device, precision)
        result[precision] = {"s_per_step_wall": round(float(wall), 3), "s_per_step_cpu": round(float(cpu), 3),
                             "steps_per_hour": round(3600 / (float(wall) + data_s)),
                             "steps_per_hour_cpu": round(3600 / (float(cpu) + data_cpu)),
                             "top_ops": top_ops(prof, 1, args.top)}
    if {"fp32", "bf16"} <= set(args.precisions):
        result["bf16_speedup_wall"] = round(result["fp32"]["s_per_step_wall"] / result["bf16"]["s_per_step_wall"], 2)
        result["bf16_speedup_cpu"] = round(result["fp32"]["s_per_step_cpu"] / result["bf16"]["s_per_step_cpu"], 2)
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", default=["default", "baseline"],
                    help="shipped names or checkpoint files (training/NAME/last.pt)")
    ap.add_argument("--data", type=Path, default=None, help="WHU root (default: a temporary synthetic set)")
    ap.add_argument("--crop", type=int, nargs=2, default=(256, 128))
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--min-views", type=int, default=3)
    ap.add_argument("--randomize", type=float, default=0.5)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--top", type=int, default=8)
    args = ap.parse_args()
    from sdlmvs_colmap.model.layers import cpu_has_fast_bf16

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from sdlmvs_colmap.synth import WhuOptions, write_whu_dataset

            data = Path(tmp) / "whu"
            write_whu_dataset(data, scenes=1, views=5, seed=5000, options=WhuOptions(samples_per_scene=4))
        out = {"threads": args.threads, "crop": list(args.crop), "views": f"{args.min_views}-{args.views}",
               "cpu_bf16": cpu_has_fast_bf16(),
               "torch": torch.__version__,
               "models": {str(w): bench_model(w, data, args) for w in args.weights}}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
