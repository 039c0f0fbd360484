"""Peak memory (RSS) per stage: densify at two map sizes, and each stage of ``reconstruct``.

    nice -n 10 .venv/bin/python bench/memory.py --work /tmp/sdlmvs_mem [--sizes 800 1600] [--views 5]

Every measurement runs in its own subprocess, so a peak is that run's alone. densify: a
synthetic nadir workspace of ``--views`` 1600 x 1200 photos (random texture, as
``densify_speed.py``) densified at each ``--sizes`` long side on the CPU with the default
band budget (``DensifyOptions.volume_mb``), with glibc's buffer reuse on (the default) and,
at ``--plain-malloc-sizes``, off (``SDLMVS_MALLOC_TUNING=0``), and at ``--whole-sizes`` also
with whole-map cost volumes
(``--volume-mb 0``, the behaviour before bands). reconstruct: a ``--photos`` synthetic flight
(default 20 photos of 1600 x 1200, reconstruct's defaults: 800-px depth maps on a CPU); a
sampler thread records the largest RSS seen while each stage runs. Prints JSON (MB = 2**20 bytes).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def densify_one(size: int, views: int, weights: str, volume_mb: float | None) -> dict:
    from densify_speed import build_workspace

    from sdlmvs_colmap.densify import DensifyOptions, densify

    with tempfile.TemporaryDirectory() as tmp:
        build_workspace(Path(tmp), 1600, 1200, views)
        before = peak_mb()
        t = time.perf_counter()
        res = densify(Path(tmp), DensifyOptions(views=views, max_size=size, weights=weights, device="cpu",
                                                volume_mb=volume_mb))
    return {"stage": "densify", "max_size": size, "views": views, "images": views,
            "network_input": sorted(set(map(tuple, res.input_size.values()))),
            "volume_mb": volume_mb, "seconds": time.perf_counter() - t, "peak_rss_mb": peak_mb(),
            "peak_before_mb": before,
            "malloc_tuning": os.environ.get("SDLMVS_MALLOC_TUNING", "1") != "0"}


class StagePeaks(logging.Handler):
    """Follows reconstruct's "[i/6 stage]" log lines; a thread keeps each stage's largest RSS."""

    def __init__(self):
        super().__init__(logging.INFO)
        import psutil

        self.proc, self.stage, self.peaks, self.stop = psutil.Process(), "setup", {}, False
        threading.Thread(target=self._sample, daemon=True).start()

    def emit(self, record):
        m = re.match(r"\[\d+/\d+ (\w+)\]", record.getMessage())
        if m:
            self.stage = m.group(1)

    def _sample(self):
        while not self.stop:
            rss = self.proc.memory_info().rss / 2**20
            self.peaks[self.stage] = max(self.peaks.get(self.stage, 0.0), rss)
            time.sleep(0.05)


def reconstruct_one(work: Path, weights: str, photos: int, width: int, height: int) -> dict:
    from sdlmvs_colmap import logger
    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    flight = work / f"flight_{photos}_{width}x{height}"
    if not (flight / "images").is_dir():
        write_flight(flight, FlightOptions(n_images=photos, width=width, height=height, seed=0))
    sampler = StagePeaks()
    logger.addHandler(sampler)
    logger.setLevel(logging.INFO)
    t = time.perf_counter()
    reconstruct(flight / "images", work / "reconstruct", ReconstructOptions(weights=weights, device="cpu",
                                                                           force=True))
    sampler.stop = True
    return {"stage": "reconstruct", "images": photos, "photo": [width, height], "seconds": time.perf_counter() - t,
            "peak_rss_mb_per_stage": {k: round(v, 1) for k, v in sampler.peaks.items()},
            "peak_rss_mb": peak_mb()}


def child(args: list[str], env: dict | None = None) -> dict:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})})
    if proc.returncode:
        return {"args": args, "error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--sizes", type=int, nargs="+", default=[800, 1600])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--whole-sizes", type=int, nargs="*", default=[800],
                    help="sizes also measured with whole-map cost volumes")
    ap.add_argument("--plain-malloc-sizes", type=int, nargs="*", default=[800],
                    help="sizes also measured with SDLMVS_MALLOC_TUNING=0")
    ap.add_argument("--photos", type=int, default=20, help="photos of the reconstruct flight")
    ap.add_argument("--photo-size", type=int, nargs=2, default=(1600, 1200), metavar=("W", "H"))
    ap.add_argument("--weights", default="default")
    ap.add_argument("--skip-reconstruct", action="store_true")
    ap.add_argument("--one", nargs="+", help=argparse.SUPPRESS)  # internal: one measurement here
    args = ap.parse_args()
    os.environ.setdefault("GLOG_minloglevel", "1")
    if args.one:
        kind, *rest = args.one
        res = densify_one(int(rest[0]), args.views, args.weights, float(rest[1]) or None) if kind == "densify" \
            else reconstruct_one(args.work, args.weights, args.photos, *args.photo_size)
        print(json.dumps(res))
        return
    args.work.mkdir(parents=True, exist_ok=True)
    from sdlmvs_colmap.densify import DensifyOptions

    common = ["--work", str(args.work), "--views", str(args.views), "--weights", args.weights,
              "--photos", str(args.photos), "--photo-size", *map(str, args.photo_size)]
    out = {"densify": [], "reconstruct": None}
    bands = str(DensifyOptions.volume_mb or 0)
    for size in args.sizes:
        runs = [(bands, "1")] + ([(bands, "0")] if size in args.plain_malloc_sizes else []) \
            + ([("0", "1")] if size in args.whole_sizes else [])
        for volume, tuning in runs:
            out["densify"].append(child([*common, "--one", "densify", str(size), volume],
                                        {"SDLMVS_MALLOC_TUNING": tuning}))
    if not args.skip_reconstruct:
        out["reconstruct"] = child([*common, "--one", "reconstruct"])
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
