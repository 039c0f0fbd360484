"""``adapt`` in fp32 and bf16 autocast on one workspace: steps per minute and held loss. Prints JSON.

    .venv/bin/python bench/adapt_speed.py --ws /tmp/e2e/B_rig/out [--minutes 1] [--threads 1]

Each precision adapts the shipped ``default`` weights for ``--minutes`` of wall clock on the
same workspace, crops and seed (``AdaptOptions`` defaults otherwise, ``--max-size`` as
densify's depth maps), one after the other, so run it on an idle machine and compare the
ratio. The held loss is each run's own (the same held crops, measured in its precision).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ws", type=Path, required=True, help="a dense workspace (WS or WS/dense)")
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-size", type=int, default=800)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    args = ap.parse_args()

    from _machine import machine

    from sdlmvs_colmap.adapt import AdaptOptions, adapt

    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for precision in args.precisions:
            res = adapt(args.ws, Path(tmp) / precision / "w.pt",
                        AdaptOptions(minutes=args.minutes, max_size=args.max_size, threads=args.threads,
                                     device="cpu", precision=precision))
            runs[precision] = {"steps": res.steps, "steps_per_minute": round(res.steps / args.minutes, 1),
                               "held_loss_start": res.loss_start, "held_loss_end": res.loss_end}
    out = {"ws": str(args.ws), "minutes": args.minutes, "threads": args.threads, "max_size": args.max_size,
           "runs": runs, "machine": machine()}
    if {"fp32", "bf16"} <= set(runs):
        out["bf16_speedup"] = round(runs["bf16"]["steps"] / max(runs["fp32"]["steps"], 1), 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
