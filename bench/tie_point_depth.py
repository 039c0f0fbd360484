"""Densify's stored depth maps against COLMAP's own tie points: a check that needs no truth.

    nice -n 5 .venv/bin/python bench/tie_point_depth.py --works /tmp/e2e/B_rig_ref /tmp/e2e/B_rig_ad_nocons

Each WORK is a finished run (``end_to_end.py --work`` folder, or any folder holding
``out/dense`` or ``dense``). ``adapt.tie_point_agreement`` per map kind: ``photometric``
(the network's depth) and ``geometric`` (what the multi-view check kept); every tie point an
undistorted image observes (reprojection error <= 2 px) against the map's depth at the
keypoint's pixel. This is the check ``reconstruct --adapt`` uses to keep or drop the adapted
maps, on ``--held-out N``: only the points whose COLMAP id is a multiple of N (5, what
``AdaptOptions.held_out_points`` keeps out of adapt's training; 0: every point, which adapt
runs before session 19 trained on). Prints JSON.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--works", type=Path, nargs="+", required=True)
    ap.add_argument("--tolerance", type=float, default=0.003, help="relative depth error counted as agreeing")
    ap.add_argument("--held-out", type=int, default=5, help="score only the points whose id is a multiple (0: all)")
    args = ap.parse_args()

    from sdlmvs_colmap.adapt import tie_point_agreement

    runs = {}
    for w in args.works:
        dense = w / "out" / "dense" if (w / "out" / "dense").is_dir() else w / "dense"
        runs[str(w)] = {kind: tie_point_agreement(dense, kind, args.tolerance, held_out=args.held_out or None)
                        for kind in ("photometric", "geometric")}
    print(json.dumps({"tolerance": args.tolerance, "held_out": args.held_out, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
