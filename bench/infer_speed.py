"""SDL-MVS inference speed: seconds and peak RSS per 768 x 384 reference view.

    nice -n 10 .venv/bin/python bench/infer_speed.py [--weights default] [--views 3 5] [--repeats 3]
        [--size 768x384] [--volume-mb 0]

Each (device, views) case runs in a fresh subprocess so its peak RSS (ru_maxrss) is its own.
CPU cases use ``--threads`` torch threads (2) and ``--precision`` (fp32, or bf16 autocast as
``densify --precision bf16``); CUDA cases (AMP) run when CUDA is available.
Speed depends only on the architecture: ``--weights none`` times a random-init network with
the paper's layout (PSS at every stage, 4 points), slower than the shipped ``default``
(stages 1-2, 2 points). ``--volume-mb`` runs the network in bands as densify does (its
default: ``DensifyOptions.volume_mb``); 0 = whole maps. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys


def _case(weights: str, views: int, device: str, repeats: int, width: int, height: int, threads: int,
          precision: str, volume_mb: float | None = None) -> dict:
    import resource
    import time

    import torch

    from sdlmvs_colmap.model import load_model

    if device == "cpu":
        torch.set_num_threads(threads)
    model = load_model(None if weights == "none" else weights, device=device)
    g = torch.Generator().manual_seed(0)
    f = 1500.0 * width / 768  # the focal length of the synthetic WHU cameras
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]]).expand(1, views, 3, 3)
    T = torch.eye(4).repeat(1, views, 1, 1)
    T[0, :, 0, 3] = -torch.arange(views, dtype=torch.float32) * 20.0
    images = torch.rand(1, views, 3, height, width, generator=g)
    args = [t.to(device) for t in (images, K.contiguous(), T, torch.tensor([125.0]), torch.tensor([155.0]))]
    times, cpu_times = [], []
    amp = (torch.autocast("cuda") if device == "cuda"
           else torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"))
    with torch.inference_mode(), amp:
        for i in range(repeats + 1):  # the first run warms up oneDNN / cuDNN
            if device == "cuda":
                torch.cuda.synchronize()
            t0, c0 = time.perf_counter(), time.process_time()
            model(*args, volume_mb=volume_mb)
            if device == "cuda":
                torch.cuda.synchronize()
            if i:
                times.append(time.perf_counter() - t0)
                cpu_times.append(time.process_time() - c0)
    out = {"device": device, "views": views, "precision": "amp" if device == "cuda" else precision,
           "seconds_per_view": min(times), "seconds_median": sorted(times)[len(times) // 2],
           "cpu_seconds_per_view": min(cpu_times),  # process time: robust to other jobs' load
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if device == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default="default", help="default, baseline, a file, or none")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size", default="768x384")
    ap.add_argument("--threads", type=int, default=2, help="CPU torch threads")
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="CPU autocast (densify --precision)")
    ap.add_argument("--volume-mb", type=float, default=0.0, help="band budget in MiB (0: whole maps)")
    ap.add_argument("--case", nargs=2, metavar=("DEVICE", "VIEWS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    width, height = (int(v) for v in a.size.split("x"))
    if a.case:
        print(json.dumps(_case(a.weights, int(a.case[1]), a.case[0], a.repeats, width, height, a.threads,
                               a.precision, a.volume_mb or None)))
        return
    import torch

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    results = []
    for device in devices:
        for views in a.views:
            cmd = [sys.executable, __file__, "--weights", a.weights, "--repeats", str(a.repeats),
                   "--size", a.size, "--threads", str(a.threads), "--precision", a.precision,
                   "--volume-mb", str(a.volume_mb),
                   "--case", device, str(views)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode:
                sys.exit(f"infer_speed: case {device}/{views} failed: {proc.stderr.strip().splitlines()[-1]}")
            results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(json.dumps({"size": a.size, "weights": a.weights, "cpu_threads": a.threads,
                      "volume_mb": a.volume_mb or None, "results": results,
                      "target_cpu_3view_s": 2.5}, indent=2))


if __name__ == "__main__":
    main()
