"""DSM with and without the support cloud (``DsmOptions.support_min_views``) on a finished run.

    nice -n 5 .venv/bin/python bench/dsm_support.py --work /tmp/e2e/A_obl [--support-views 0 2 1]

WORK is an ``end_to_end.py --work`` folder. The DSM is rebuilt from the run's own
``out/fused.ply`` (no network, no refusion of the main cloud) once per value of
``--support-views`` (0: off, interpolation only; N: empty cells first take the cloud fused
with N agreeing views) and ``--max-uncertainty`` (its cells up to that uncertainty), written
to ``WORK/dsm_support/``, and scored against the truth over the inner footprint as ``end_to_end.py`` scores ``out/dsm.tif`` (completeness@1 m, median
|dz|), with ``dsm_breakdown.py``'s split by ground / raised cells. Tune on family A; report
family B with the chosen value only. Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--support-views", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--max-uncertainty", type=float, nargs="+", default=[0.5],
                    help="DsmOptions.support_max_uncertainty_m values (0: no limit)")
    ap.add_argument("--buffer", type=float, default=2.0, help="as end_to_end.py --buffer")
    ap.add_argument("--min-cover", type=int, default=3, help="as end_to_end.py --min-cover")
    args = ap.parse_args()

    from dsm_accuracy import inner_footprint_mask
    from dsm_breakdown import breakdown

    from sdlmvs_colmap.dsm import DsmOptions, make_dsm
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    flight, out = args.work / "flight", args.work / "out"
    truth = json.loads((flight / "truth.json").read_text())
    mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", args.work / "inner_mask.tif", args.min_cover)
    (args.work / "dsm_support").mkdir(exist_ok=True)
    runs = []
    cases = [(0, None)] if 0 in args.support_views else []
    cases += [(v, u or None) for v in args.support_views if v for u in args.max_uncertainty]
    for views, max_unc in cases:
        tif = args.work / "dsm_support" / f"dsm_support{views}_{max_unc}.tif"
        t0 = time.perf_counter()
        r = make_dsm(out, tif, DsmOptions(points=out / "fused.ply", support_min_views=views or None,
                                          support_max_uncertainty_m=max_unc, images=False))
        seconds = time.perf_counter() - t0
        e = eval_dsm(tif, flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
        b = breakdown(args.work, tif)
        runs.append({"support_min_views": views or None, "support_max_uncertainty_m": max_unc, "seconds": round(seconds, 1),
                     "median_abs_dz": e["median_abs_dz"], "completeness_1m": e["completeness_1m"],
                     "measured_fraction": r.completeness, "supported_fraction": r.supported_fraction,
                     "filled_fraction": r.filled_fraction,
                     "ground": {k: b["ground"][k] for k in ("share", "within_1m", "supported", "filled")},
                     "raised": {k: b["raised"][k] for k in ("share", "within_1m", "supported", "filled")}})
    print(json.dumps({"work": str(args.work), "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
