"""A classical prior inside the cascade: stage logits + beta x ZNCC, on the WHU-format test crops.

    nice -n 10 .venv/bin/python bench/zncc_prior.py [--family A B] [--weights default]
        [--beta 0 10 20] [--stages 1 2] [--window 7] [--upsample 4] [--views 3] [--limit 16]
        [--passes 1 2 4] [--scales 1 1,0.75,1.5]
    .venv/bin/python bench/zncc_prior.py --beta 10 --save /tmp/default_zncc10.pt   # for densify --weights

An inference-time lever (issue 12: the network is metres wrong where a ZNCC plane sweep is
not, and the other way round): ``SDLMVSConfig.zncc_weight`` and its fields
(``sdlmvs_colmap/model/zncc.py``). Before the softmax of each stage in ``--stages``, the
regularised cost (B, D, h, w) gets ``beta`` x the sources' mean ``--window`` ZNCC of the grey
images at ``--upsample`` x the stage's resolution, at the stage's own per-pixel hypotheses.
Where the crops are textured the ZNCC is sharp and pulls the stage towards it; where they
are not, it is flat and the network decides. The weights are the same; the trained network
never saw the prior. Tune beta on family A; B is held out. ``--passes``: the test-time
flips of ``model/tta.py`` (``SDLMVSConfig.test_passes``), ``--scales`` its resized views
(``SDLMVSConfig.test_scales``), each setting scored at every beta.
Each crop is scored as ``sdlmvs_colmap.evaluate`` scores it. Prints JSON; ``--save`` writes a
weights file instead.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sdlmvs_colmap.cli.densify import scales_arg  # noqa: E402
from sdlmvs_colmap.evaluate import EvalOptions, evaluate  # noqa: E402
from sdlmvs_colmap.model import load_model  # noqa: E402
from sdlmvs_colmap.model.weights import read_checkpoint, resolve_weights  # noqa: E402


def with_prior(weights: str, beta: float, stages: list[int], window: int, upsample: int, passes: int = 1,
               scales: tuple[float, ...] = (1.0,)):
    """``weights``' network with the prior's ``SDLMVSConfig`` fields, ``test_passes`` and
    ``test_scales`` set (beta 0, one pass, scale 1: unchanged)."""
    model = load_model(weights)
    model.config = dataclasses.replace(model.config, zncc_weight=beta, zncc_stages=tuple(stages),
                                       zncc_window=window, zncc_upsample=upsample, test_passes=passes,
                                       test_scales=scales)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", nargs="+", default=["A", "B"], choices=["A", "B"])
    ap.add_argument("--test-root", type=Path, default=Path("data/whu_test"), help="family-A test set")
    ap.add_argument("--test-root-b", type=Path, default=Path("data/whu_test_b"), help="family-B test set")
    ap.add_argument("--weights", default="default")
    ap.add_argument("--beta", type=float, nargs="+", default=[0.0, 10.0, 20.0])
    ap.add_argument("--stages", type=int, nargs="+", default=[1, 2], help="1-based stages that get the prior")
    ap.add_argument("--window", type=int, default=7)
    ap.add_argument("--upsample", type=int, default=4, help="ZNCC at this many times a stage's resolution (at most full)")
    ap.add_argument("--save", type=Path, default=None,
                    help="write --weights with the prior (the first --beta) here, for densify --weights; no scoring")
    ap.add_argument("--passes", type=int, nargs="+", default=[1], choices=(1, 2, 3, 4),
                    help="test-time passes (SDLMVSConfig.test_passes); --save writes the first")
    ap.add_argument("--scales", nargs="+", default=[(1.0,)], type=scales_arg,
                    help="test-time scale sets, each a comma list (SDLMVSConfig.test_scales, e.g. 1,0.75,1.5); "
                         "--save writes the first")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.save:
        ckpt = read_checkpoint(resolve_weights(a.weights))
        model = with_prior(a.weights, a.beta[0], a.stages, a.window, a.upsample, a.passes[0], a.scales[0])
        torch.save({**ckpt, "config": model.config.to_dict()}, a.save)  # step and provenance kept
        print(json.dumps({"saved": str(a.save), "config": model.config.to_dict()}, indent=1))
        return
    runs = []
    for family in a.family:
        root = a.test_root if family == "A" else a.test_root_b
        if not (root / "index.txt").exists():
            raise SystemExit(f"error: {root}: no test set (bench/ablation.py --family {family} writes it)")
        for beta, passes, scales in itertools.product(a.beta, a.passes, a.scales):
            model = with_prior(a.weights, beta, a.stages, a.window, a.upsample, passes, scales)
            t = time.perf_counter()
            r = evaluate(root, EvalOptions(views=a.views, limit=a.limit), model=model)
            runs.append({"family": family, "beta": beta, "passes": passes, "scales": list(scales), **{k: r[k] for k in ("mae", "acc_0.6m", "acc_3interval", "sigma_auc")},
                         "n_images": r["n_images"], "seconds": round(time.perf_counter() - t, 1)})
            print(json.dumps(runs[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"weights": a.weights, "stages": a.stages, "window": a.window, "upsample": a.upsample, "views": a.views,
                      "limit": a.limit, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
