"""A finished run's DSM made again with other ``DsmOptions``, from its own fused cloud.

    nice -n 5 .venv/bin/python bench/dsm_options.py --work /tmp/e2e/As_rig [/tmp/e2e/B_rig ...] \
        --case defaults --case survey_terrain_window_m=none [--case "fill_survey=false,min_island_m2=8"]

WORK is an ``end_to_end.py --work`` folder. For each WORK and ``--case`` (``defaults``, or
comma-separated ``FIELD=VALUE`` changes to ``DsmOptions``' defaults: a number, true / false or
none), ``make_dsm`` runs on WORK's ``out/`` with ``points=out/fused.ply`` (no network, no
refusion of the main cloud; the support cloud is fused again, as ``dsm`` does) into
``WORK/dsm_options/``. Each DSM is scored as ``end_to_end.py`` scores ``out/dsm.tif``
(completeness@1 m, median |dz| over the inner footprint), with ``dsm_breakdown.py``'s split by
ground / raised cells and state (nodata, measured, filled, supported). Tune on family A; report
family B with the chosen case only. ``--stored`` scores the run's own ``out/dsm.tif`` first, as
the code of the run made it. Prints JSON.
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
    ap.add_argument("--work", type=Path, nargs="+", required=True)
    ap.add_argument("--case", dest="cases", action="append", default=[], metavar="FIELD=VALUE[,...]",
                    help="DsmOptions changes, or 'defaults'; repeat for more DSMs")
    ap.add_argument("--stored", action="store_true", help="also score WORK/out/dsm.tif as it is")
    ap.add_argument("--buffer", type=float, default=2.0, help="as end_to_end.py --buffer")
    ap.add_argument("--min-cover", type=int, default=3, help="as end_to_end.py --min-cover")
    args = ap.parse_args()

    from _reuse import option_changes
    from dsm_accuracy import inner_footprint_mask
    from dsm_breakdown import breakdown

    from sdlmvs_colmap.dsm import DsmOptions, make_dsm
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    cases = args.cases or ["defaults"]
    changes = {c: ({} if c == "defaults" else option_changes(c.split(","), DsmOptions)) for c in cases}
    works = []
    for work in args.work:
        flight, out = work / "flight", work / "out"
        truth = json.loads((flight / "truth.json").read_text())
        mask = inner_footprint_mask(truth, flight / "dsm_gt.tif", work / "inner_mask.tif", args.min_cover)
        (work / "dsm_options").mkdir(exist_ok=True)
        runs = []

        def score(case: str, tif: Path, **extra) -> None:
            e = eval_dsm(tif, flight / "dsm_gt.tif", EvalOptions(mask=mask, buffer_m=args.buffer))
            b = breakdown(work, tif)
            runs.append({"case": case, "dsm": str(tif), **extra,
                         "completeness_1m": e["completeness_1m"], "median_abs_dz": e["median_abs_dz"],
                         **{k: {s: b[k][s] for s in ("share", "within_1m", "nodata", "measured", "filled", "supported")}
                            for k in ("ground", "raised")}})

        if args.stored:
            score("stored", out / "dsm.tif")
        for i, case in enumerate(cases):
            tif = work / "dsm_options" / f"dsm_{i}.tif"
            t0 = time.perf_counter()
            r = make_dsm(out, tif, DsmOptions(points=out / "fused.ply", images=False, **changes[case]))
            score(case, tif, changes=changes[case], seconds=round(time.perf_counter() - t0, 1),
                  measured_fraction=r.completeness, supported_fraction=r.supported_fraction,
                  filled_fraction=r.filled_fraction)
        works.append({"work": str(work), "runs": runs})
    print(json.dumps({"works": works}, indent=1))


if __name__ == "__main__":
    main()
