"""Variance vs group-wise correlation cost (issue 12): twin runs of ``training/cost_twins.sh``
at equal steps on the WHU-format test crops of family A (the training generator) and family B
(held out), next to the ZNCC floor and the shipped ``default``. Prints JSON.

    nice -n 10 .venv/bin/python bench/cost_twins.py [--runs variance=training/twin_variance
        gwc=training/twin_gwc] [--steps 2500 5500] [--family both] [--views 3 5] [--limit 16]

A run folder's step S is ``snapshots/step_XXXXXX.pt`` (model only, written every 250 steps), or
its ``last.pt`` when that holds step S. Per family, step and view count: the paper's four
metrics of each run (``sdlmvs_colmap.evaluate``, also as ``seen``), the shipped reference and
the floor once, and the ratios gwc / variance and each / floor. Each run's set-A validation
history (``history.json``) is copied in.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ablation import ensure_test_set  # noqa: E402
from classical_floor import evaluate_floor  # noqa: E402

from sdlmvs_colmap.evaluate import EvalOptions, evaluate  # noqa: E402


def checkpoint_at(run: Path, step: int) -> Path:
    """The model of ``run`` after ``step`` steps (a snapshot, or last.pt if it is that step)."""
    import torch

    snap = run / "snapshots" / f"step_{step:06d}.pt"
    if snap.exists():
        return snap
    last = run / "last.pt"
    if last.exists() and torch.load(last, map_location="cpu", weights_only=True)["step"] == step:
        return last
    raise SystemExit(f"error: {run} has no checkpoint at step {step}")


def _history(run: Path) -> list:
    path = run / "history.json"
    return json.loads(path.read_text()) if path.exists() else []


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=["variance=training/twin_variance", "gwc=training/twin_gwc"],
                    metavar="NAME=RUN_DIR")
    ap.add_argument("--steps", type=int, nargs="+", required=True)
    ap.add_argument("--family", choices=("A", "B", "both"), default="both")
    ap.add_argument("--test-root", type=Path, default=Path("data/whu_test"))
    ap.add_argument("--test-root-b", type=Path, default=Path("data/whu_test_b"))
    ap.add_argument("--reference", default="default", help="shipped weights evaluated alongside ('' = none)")
    ap.add_argument("--views", type=int, nargs="+", default=[3, 5])
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    runs = dict(r.split("=", 1) for r in a.runs)
    import torch

    torch.set_num_threads(a.threads)
    out = {"limit": a.limit, "runs": {n: {"dir": d, "history": _history(Path(d))} for n, d in runs.items()},
           "families": {}}
    for family in (("A", "B") if a.family == "both" else (a.family,)):
        root = a.test_root if family == "A" else a.test_root_b
        seed = ensure_test_set(family, root, 4, 4, (768, 384))
        fam = {"test_root": str(root), "test_seed": seed,
               "zncc_floor": {f"{v}_views": r for v, r in evaluate_floor(root, tuple(a.views), a.limit).items()},
               "steps": {}}
        for views in a.views:
            if a.reference:
                fam.setdefault("reference", {"weights": a.reference})[f"{views}_views"] = evaluate(
                    root, EvalOptions(views=views, weights=a.reference, limit=a.limit, threads=a.threads))
        for step in a.steps:
            at = fam["steps"][str(step)] = {}
            for name, run in runs.items():
                weights = str(checkpoint_at(Path(run), step))
                for views in a.views:
                    r = evaluate(root, EvalOptions(views=views, weights=weights, limit=a.limit, threads=a.threads))
                    at.setdefault(name, {"weights": weights})[f"{views}_views"] = r
            for views in a.views:
                key = f"{views}_views"
                floor = fam["zncc_floor"][key]["mae"]
                ratios = {f"{n}_over_zncc": at[n][key]["mae"] / floor for n in runs}
                if {"gwc", "variance"} <= set(runs):
                    ratios["gwc_over_variance"] = at["gwc"][key]["mae"] / at["variance"][key]["mae"]
                    ratios["seen_gwc_over_variance"] = (at["gwc"][key]["seen"]["mae"]
                                                        / at["variance"][key]["seen"]["mae"])
                at.setdefault("ratios", {})[key] = ratios
            print(f"family {family} step {step}: " + json.dumps(at["ratios"]), file=sys.stderr, flush=True)
        out["families"][family] = fam
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
