"""Ablation: shipped ``default`` (full SDL-MVS) vs ``baseline`` (PSS off, fixed range, uniform
intervals; Cas-MVSNet-like) on a synthetic WHU-format test set, 3 and 5 views.

    nice -n 10 .venv/bin/python bench/ablation.py [--test-root data/whu_test] [--limit 16]
        [--default PATH] [--baseline PATH] [--threads 2]

The test set is written on first use with seed 7000 (training data uses seed 1000; scene
names encode the seed, so the sets are disjoint). ``--default`` / ``--baseline`` evaluate a
training checkpoint instead of the shipped weights. Prints one JSON object: per model and
view count the four paper metrics, plus the targets (default MAE <= 0.75 x baseline MAE,
default MAE <= 0.25 m, default <0.6 m >= 90 %).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sdlmvs_colmap.evaluate import EvalOptions, evaluate, format_table

TEST_SEED = 7000


def ensure_test_set(root: Path, scenes: int, samples: int) -> None:
    from sdlmvs_colmap.synth import WhuOptions, write_whu_dataset

    write_whu_dataset(root, scenes=scenes, views=5, seed=TEST_SEED, options=WhuOptions(samples_per_scene=samples))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test-root", type=Path, default=Path("data/whu_test"))
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--samples-per-scene", type=int, default=4)
    ap.add_argument("--limit", type=int, default=16, help="samples evaluated per case (0 = all)")
    ap.add_argument("--default", default="default", help="weights for the full model")
    ap.add_argument("--baseline", default="baseline", help="weights for the baseline")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    ensure_test_set(a.test_root, a.scenes, a.samples_per_scene)
    table, flat = {}, {}
    for name, weights in (("default", a.default), ("baseline", a.baseline)):
        for views in a.views:
            r = evaluate(a.test_root, EvalOptions(views=views, weights=weights, limit=a.limit,
                                                  device=a.device, threads=a.threads))
            table.setdefault(name, {})[f"{views}_views"] = {**r, "weights": str(weights)}
            flat[f"{name} {views}v"] = r
    targets = {}
    for views in a.views:
        d, b = table["default"][f"{views}_views"], table["baseline"][f"{views}_views"]
        targets[f"{views}_views"] = {
            "mae_ratio_default_over_baseline": d["mae"] / b["mae"],
            "ratio_le_0.75": d["mae"] <= 0.75 * b["mae"],
            "default_mae_le_0.25m": d["mae"] <= 0.25,
            "default_acc_0.6m_ge_0.90": d["acc_0.6m"] >= 0.90,
        }
    print(format_table(flat), file=sys.stderr, flush=True)
    print(json.dumps({"test_root": str(a.test_root), "test_seed": TEST_SEED, "limit": a.limit,
                      "results": table, "targets": targets}, indent=2))


if __name__ == "__main__":
    main()
