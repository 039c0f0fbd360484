"""A finished run adapted on its own photos and stored depth, then densified again.

    nice -n 5 .venv/bin/python bench/adapt_stored.py --work /tmp/e2e/A_rig_ref --out /tmp/e2e/A_rig_ad \
        --minutes 5 [--set w_pseudo=0 --set lr=3e-4 ...]

WORK is an ``end_to_end.py --work`` folder (or ``refine_stored.py --out``). OUT gets a
hard-linked copy of it (``flight/`` linked; WORK stays as it is). ``sdlmvs adapt`` runs on
the copy with the run's weights, map size and precision and ``AdaptOptions`` changed by each
``--set FIELD=VALUE``; the copy's filtered depth maps are its pseudo labels unless
``w_pseudo=0``. Then the copy is densified from scratch with the adapted weights and the
run's other densify settings. Score OUT with ``bench/fusion_tolerance.py --work OUT`` (and
``bench/workspace_depth.py``) like any run. Tune on family A; report B with the chosen
values only. Adapt has a time budget, so its steps depend on the machine and its load. Prints
JSON: the options, adapt's steps and held losses, densify's seconds and
kept fractions.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="an AdaptOptions field and its number (or none)")
    args = ap.parse_args()

    import torch
    from _reuse import densify_options_of, linked_copy, option_changes

    from sdlmvs_colmap.adapt import AdaptOptions, adapt
    from sdlmvs_colmap.densify import densify

    changes = option_changes(args.sets, AdaptOptions)
    meta = linked_copy(args.work, args.out)
    torch.set_num_threads(args.threads)
    weights = args.out / "out" / "adapt" / "weights.pt"
    t = time.perf_counter()
    res = adapt(args.out / "out", weights, AdaptOptions(
        minutes=args.minutes, weights=meta["weights"], max_size=meta["max_size"],
        precision=meta.get("precision", "fp32"), **changes))
    adapt_seconds = time.perf_counter() - t
    dens = densify(args.out / "out", densify_options_of(meta, weights=str(weights), force=True))
    print(json.dumps({"work": str(args.work), "out": str(args.out), "minutes": args.minutes,
                      "adapt_options": changes, "adapt_seconds": adapt_seconds, "steps": res.steps,
                      "held_loss": [res.loss_start, res.loss_end],
                      "held_terms": {"start": res.terms_start, "end": res.terms_end},
                      "densify_seconds": dens.seconds, "valid_photometric": dens.mean_valid_photometric,
                      "valid_geometric": dens.mean_valid_geometric}, indent=1))


if __name__ == "__main__":
    main()
