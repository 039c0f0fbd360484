"""Ablation: shipped ``default`` (full SDL-MVS) vs ``baseline`` (PSS off, fixed range, uniform
intervals; Cas-MVSNet-like) vs the classical ZNCC floor, on synthetic WHU-format test sets of
family A (the training generator) and / or family B (held out), 3 and 5 views.

    nice -n 10 .venv/bin/python bench/ablation.py [--family A|B|both] [--limit 16]
        [--test-root data/whu_test] [--test-root-b data/whu_test_b]
        [--default PATH] [--baseline PATH] [--threads 2] [--size 768x384] [--refine]

Test sets are written on first use: family A with seed 7000 (training data uses seeds 1000
and 2000; scene names encode the seed, so the sets are disjoint), family B
(``sdlmvs_colmap.synth.family_b``, never trained on) with seed 9100. ``--default`` /
``--baseline`` evaluate a training checkpoint instead of the shipped weights. Prints one JSON
object: per family, model and view count the four paper metrics, the targets (default MAE
<= 0.75 x baseline MAE, default MAE <= 0.25 m, default <0.6 m >= 90 %) and each network's
MAE over the ZNCC floor's; each network also as ``seen`` (``sdlmvs_colmap.evaluate``: no depth
where no source sees the pixel at its estimated depth, the floor's own rule) with the ratios
taken on it too. ``--refine`` adds ``default_refined``: default's depth after densify's
photometric refinement (``sdlmvs_colmap.refine``), what ``sdlmvs densify`` writes.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/classical_floor.py

from classical_floor import evaluate_floor  # noqa: E402

from sdlmvs_colmap.evaluate import EvalOptions, evaluate, format_table  # noqa: E402
from sdlmvs_colmap.refine import RefineOptions  # noqa: E402

TEST_SEED = 7000
TEST_SEED_B = 9100


def ensure_test_set(family: str, root: Path, scenes: int, samples: int, size: tuple[int, int]) -> int:
    """Write the family's test set under ``root`` if missing; returns its seed."""
    w, h = size
    if family == "A":
        from sdlmvs_colmap.synth import WhuOptions, write_whu_dataset

        write_whu_dataset(root, scenes=scenes, views=5, seed=TEST_SEED,
                          options=WhuOptions(width=w, height=h, samples_per_scene=samples))
        return TEST_SEED
    from sdlmvs_colmap.synth.family_b import WhuBOptions, write_whu_dataset_b

    write_whu_dataset_b(root, scenes=scenes, views=5, seed=TEST_SEED_B,
                        options=WhuBOptions(width=w, height=h, samples_per_scene=samples))
    return TEST_SEED_B


def run_family(root: Path, a: argparse.Namespace) -> tuple[dict, dict, dict]:
    """(results, targets, flat table rows) of one test set."""
    table, flat = {}, {}
    for name, weights in (("default", a.default), ("baseline", a.baseline)):
        for views in a.views:
            r = evaluate(root, EvalOptions(views=views, weights=weights, limit=a.limit,
                                           device=a.device, threads=a.threads))
            table.setdefault(name, {})[f"{views}_views"] = {**r, "weights": str(weights)}
            flat[f"{name} {views}v"] = r
            flat[f"{name} {views}v seen"] = {**r["seen"], "n_images": r["n_images"],
                                             "seconds_per_image": r["seconds_per_image"]}
    if a.refine:  # the depth densify writes: the network's, then its photometric refinement
        for views in a.views:
            r = evaluate(root, EvalOptions(views=views, weights=a.default, limit=a.limit, device=a.device,
                                           threads=a.threads, refine=RefineOptions()))
            table.setdefault("default_refined", {})[f"{views}_views"] = {**r, "weights": str(a.default)}
            flat[f"default+refine {views}v"] = r
    for views, r in evaluate_floor(root, tuple(a.views), a.limit).items():
        table.setdefault("zncc_floor", {})[f"{views}_views"] = r
        flat[f"zncc {views}v"] = r
    targets = {}
    for views in a.views:
        key = f"{views}_views"
        d, b, z = table["default"][key], table["baseline"][key], table["zncc_floor"][key]
        targets[key] = {
            "mae_ratio_default_over_baseline": d["mae"] / b["mae"],
            "ratio_le_0.75": d["mae"] <= 0.75 * b["mae"],
            "default_mae_le_0.25m": d["mae"] <= 0.25,
            "default_acc_0.6m_ge_0.90": d["acc_0.6m"] >= 0.90,
            "mae_ratio_default_over_zncc": d["mae"] / z["mae"],
            "mae_ratio_baseline_over_zncc": b["mae"] / z["mae"],
            # like for like: no network depth where no source sees it, as the floor never has
            "seen_mae_ratio_default_over_zncc": d["seen"]["mae"] / z["mae"],
            "seen_mae_ratio_default_over_baseline": d["seen"]["mae"] / b["seen"]["mae"],
            "seen_default_acc_0.6m_ge_0.90": d["seen"]["acc_0.6m"] >= 0.90,
        }
        if "default_refined" in table:
            r = table["default_refined"][key]
            targets[key].update({"mae_ratio_refined_over_zncc": r["mae"] / z["mae"],
                                 "mae_ratio_refined_over_baseline": r["mae"] / b["mae"],
                                 "refined_acc_0.6m_ge_0.90": r["acc_0.6m"] >= 0.90})
    return table, targets, flat


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", choices=("A", "B", "both"), default="A")
    ap.add_argument("--test-root", type=Path, default=Path("data/whu_test"), help="family-A test set")
    ap.add_argument("--test-root-b", type=Path, default=Path("data/whu_test_b"), help="family-B test set")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--samples-per-scene", type=int, default=4)
    ap.add_argument("--size", default="768x384", help="WxH of written test sets (multiples of 16)")
    ap.add_argument("--limit", type=int, default=16, help="samples evaluated per case (0 = all)")
    ap.add_argument("--default", default="default", help="weights for the full model")
    ap.add_argument("--baseline", default="baseline", help="weights for the baseline")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--refine", action="store_true",
                    help="also score default's depth after densify's photometric refinement (refine.py)")
    a = ap.parse_args(argv)
    size = tuple(int(v) for v in a.size.lower().split("x"))
    import torch

    torch.set_num_threads(a.threads)  # the ZNCC floor runs outside evaluate()
    out = {"limit": a.limit, "families": {}}
    for family in (("A", "B") if a.family == "both" else (a.family,)):
        root = a.test_root if family == "A" else a.test_root_b
        seed = ensure_test_set(family, root, a.scenes, a.samples_per_scene, size)
        table, targets, flat = run_family(root, a)
        print(f"family {family} ({root})\n{format_table(flat)}", file=sys.stderr, flush=True)
        out["families"][family] = {"test_root": str(root), "test_seed": seed, "results": table,
                                   "targets": targets}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
