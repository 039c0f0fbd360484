"""A finished run densified again with other source-view options (the network reruns).

    nice -n 5 .venv/bin/python bench/view_options.py --work /tmp/e2e/A_rig --out /tmp/e2e/A_rig_axis25 \
        --set axis_angle_sigma_deg=25 [--set coverage_decay=0.25 ...]

WORK is an ``end_to_end.py --work`` folder. OUT gets a hard-linked copy of its workspace
(densify replaces files atomically, so WORK stays as it is; ``flight/`` is linked), densified
from scratch with the run's own densify settings (weights, views, map size, precision,
refinement, filter) and ``ViewOptions`` changed by each ``--set FIELD=VALUE``. Score OUT's
DSM with ``bench/fusion_tolerance.py --work OUT`` like any run. Tune on family A; report B
with the chosen values only. Prints JSON: the options, densify's seconds and kept fractions,
and how many photos got other sources.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="a ViewOptions field and its value (number or true/false)")
    args = ap.parse_args()

    from _reuse import densify_options_of, linked_copy, option_changes

    from sdlmvs_colmap.densify import densify
    from sdlmvs_colmap.views import ViewOptions

    changes = option_changes(args.sets, ViewOptions)
    meta = linked_copy(args.work, args.out)
    opts = densify_options_of(meta, force=True)
    res = densify(args.out / "out", dataclasses.replace(
        opts, view_options=dataclasses.replace(opts.view_options, **changes)))
    after = json.loads((args.out / "out" / "dense" / "stereo" / "densify.json").read_text())["images"]
    other = sum(after[n]["sources"] != meta["images"][n]["sources"] for n in after if n in meta["images"])
    print(json.dumps({"work": str(args.work), "out": str(args.out), "view_options": changes,
                      "seconds": res.seconds, "valid_photometric": res.mean_valid_photometric,
                      "valid_geometric": res.mean_valid_geometric, "photos_with_other_sources": other,
                      "photos": len(after)}, indent=1))


if __name__ == "__main__":
    main()
