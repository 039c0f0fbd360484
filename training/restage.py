"""Start a new training stage from a checkpoint's weights, optionally with a cheaper PSS or
the visibility-aware cost (``SDLMVSConfig.visibility``, stage 6).

    .venv/bin/python training/restage.py training/default/last.pt runs/default_s3/init.pt \
        --pss-points 2 --pss-stages 1,2
    .venv/bin/python training/restage.py training/baseline/last.pt runs/baseline_s3/init.pt
    .venv/bin/python training/restage.py training/default/last.pt training/default_s6/init.pt --visibility on

Writes a checkpoint with the (changed) config and the model weights only: no optimiser
state, so ``sdlmvs train --init`` starts it at step 0 with a fresh Adam, the same for both
nets. The PSS reduction is :func:`sdlmvs_colmap.model.weights.reduce_pss`.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from sdlmvs_colmap.atomic import atomic_path
from sdlmvs_colmap.model import SDLMVSConfig
from sdlmvs_colmap.model.weights import read_checkpoint, reduce_pss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--pss-points", type=int, default=None)
    ap.add_argument("--pss-stages", default=None, help="e.g. 1,2")
    ap.add_argument("--visibility", choices=("on", "off"), default=None)
    a = ap.parse_args()
    ckpt = read_checkpoint(a.src)
    config = SDLMVSConfig.from_dict(ckpt["config"])
    stages = tuple(int(k) for k in a.pss_stages.split(",")) if a.pss_stages else config.pss_stages
    state, config = reduce_pss(ckpt["model"], config, a.pss_points or config.pss_points, stages)
    if a.visibility is not None:  # no weights change: the cost is taken over other views
        config = dataclasses.replace(config, visibility=a.visibility == "on")
    a.dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(a.dst) as tmp:
        torch.save({"config": config.to_dict(), "model": state, "step": 0, "history": [],
                    "restaged_from": str(a.src)}, tmp)
    print(a.dst)


if __name__ == "__main__":
    main()
