"""Interpolate a fine-tune with the weights it started from (WiSE-FT), or average snapshots.

    .venv/bin/python training/interpolate.py sdlmvs_colmap/weights/default.pt \\
        training/rig/snapshots/step_002000.pt --alpha 0.5 -o /tmp/wise_0.5.pt
    .venv/bin/python training/interpolate.py training/photo_tex_lr3e5/snapshots/step_00{7750,8000,8250,8500,8750,9000}.pt \\
        -o /tmp/mean.pt

With ``--alpha`` and two files, writes ``(1 - alpha) * BASE + alpha * TUNED``
(model.weights.interpolate_weights; alpha 0 is BASE, 1 is TUNED); without it, the uniform mean
of all the files (model.weights.average_weights). Either is a weights file that ``--weights``
and the benches read.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from sdlmvs_colmap.atomic import atomic_path
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model.weights import average_weights, interpolate_weights


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("weights", type=Path, nargs="+",
                   help="BASE TUNED with --alpha (the weights the fine-tune started from, then the fine-tune); "
                        "otherwise the files to average")
    p.add_argument("--alpha", type=float, help="weight of TUNED, in [0, 1]")
    p.add_argument("-o", "--output", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        if args.alpha is None:
            weights = average_weights(args.weights)
        elif len(args.weights) != 2:
            raise SdlmvsError(f"--alpha interpolates two weights files, got {len(args.weights)}")
        else:
            weights = interpolate_weights(*args.weights, args.alpha)
    except SdlmvsError as e:
        print(f"interpolate: {e}", file=sys.stderr)
        return 2
    with atomic_path(args.output) as tmp:
        torch.save(weights, tmp)
    print(args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
