"""How often adapt's pseudo labels are right: a finished run's filtered maps against ray-cast truth.

    nice -n 5 .venv/bin/python bench/pseudo_labels.py --work /tmp/e2e/A_rig_ref [--every 8]

WORK is an ``end_to_end.py --work`` folder (truth in ``WORK/flight``). For every N-th photo the
labels ``adapt`` would take from its filtered depth map (``adapt.pseudo_labels``) are scored
under each gate setting: no gate, the depth-edge gate (``pseudo_max_step``), the sigma gate
(``pseudo_max_rel_sigma``) and both (the defaults). Pooled over the photos: ``kept``, the share
of the filtered pixels that become labels, and ``within_0.5m``, the share of those labels within
0.5 m of the truth. Tune the gates on family A only. Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--every", type=int, default=8)
    args = ap.parse_args()

    import rasterio
    from slab_depth import dsm_raycast

    from sdlmvs_colmap.adapt import AdaptOptions, pseudo_labels
    from sdlmvs_colmap.workspace import open_workspace

    with rasterio.open(args.work / "flight" / "dsm_gt.tif") as ds:
        dsm, transform = ds.read(1).astype(np.float64), ds.transform
    ws = open_workspace(args.work / "out", depth_type="geometric")
    offset = np.asarray(ws.georef.offset, float)
    d = AdaptOptions()
    gates = {"none": (None, None), "edge": (d.pseudo_max_step, None), "sigma": (None, d.pseudo_max_rel_sigma),
             "edge+sigma (defaults)": (d.pseudo_max_step, d.pseudo_max_rel_sigma)}
    counts = {k: [0, 0] for k in gates}
    filtered = 0
    views = ws.views[:: args.every]
    for view in views:
        depth = ws.read_depth(view)
        h, w = depth.shape
        truth = dsm_raycast(view.K_at(w, h), view.cam_from_world, (w, h), dsm, transform, offset,
                            0.5 * float(depth[depth > 0].min()), 2.0 * float(depth.max()))
        scored = truth > 0
        filtered += int((scored & (depth > 0)).sum())
        sigma = ws.read_sigma(view, depth.shape)
        for k, (max_step, max_rel_sigma) in gates.items():
            labels = pseudo_labels(depth, sigma, max_step, max_rel_sigma)
            m = scored & (labels > 0)
            counts[k][0] += int(m.sum())
            counts[k][1] += int((m & (np.abs(labels - truth) < 0.5)).sum())
    print(json.dumps({"work": str(args.work), "photos": len(views), "filtered_pixels": filtered,
                      "gates": {k: {"pseudo_max_step": gates[k][0], "pseudo_max_rel_sigma": gates[k][1],
                                    "kept": n / max(filtered, 1), "within_0.5m": g / max(n, 1)}
                                for k, (n, g) in counts.items()}}, indent=1))


if __name__ == "__main__":
    main()
