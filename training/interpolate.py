"""Interpolate a fine-tune with the weights it started from (WiSE-FT).

    .venv/bin/python training/interpolate.py sdlmvs_colmap/weights/default.pt \\
        training/rig/snapshots/step_002000.pt --alpha 0.5 -o /tmp/wise_0.5.pt

writes ``(1 - alpha) * BASE + alpha * TUNED`` (model.weights.interpolate_weights) as a weights
file that ``--weights`` and the benches read; alpha 0 is BASE, 1 is TUNED.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from sdlmvs_colmap.atomic import atomic_path
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model.weights import interpolate_weights


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("base", type=Path, help="the weights the fine-tune started from")
    p.add_argument("tuned", type=Path, help="the fine-tuned weights (snapshot or checkpoint)")
    p.add_argument("--alpha", type=float, required=True, help="weight of TUNED, in [0, 1]")
    p.add_argument("-o", "--output", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        weights = interpolate_weights(args.base, args.tuned, args.alpha)
    except SdlmvsError as e:
        print(f"interpolate: {e}", file=sys.stderr)
        return 2
    with atomic_path(args.output) as tmp:
        torch.save(weights, tmp)
    print(args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
