"""Densify's stored depth maps, before and after its geometric filter, against ray-cast truth.

    nice -n 5 .venv/bin/python bench/workspace_depth.py --works /tmp/e2e/A_rig /tmp/e2e/A_rig_gwc [--every 4]

Each WORK is a finished ``end_to_end.py --work`` folder of the *same* flight (``--from``
reruns with other weights share the flight and SfM), so the truth is ray-cast once per photo
(``slab_depth.dsm_raycast``) and reused. No network runs: this scores what densify wrote,
``photometric`` (the network's depth) and ``geometric`` (the pixels its multi-view check
kept), per photo and pooled by the camera's tilt off nadir (nadir <= 10 deg, oblique above).
Per map: ``kept`` (fraction of truth pixels with a depth), ``within_0.5m`` and
``within_0.1m`` among the kept, and ``good`` = within 0.5 m and kept, over all truth pixels
(what fusion can turn into correct points). Photometric maps also get ``sigma_auc`` and ``confidence_auc``: how well
low DHD sigma / high confidence pick the pixels within 0.5 m (ROC AUC, 0.5 = no better than
chance, below 0.5 = backwards; pooled = mean over photos weighted by pixels). Where two runs
differ end to end, this says whether the difference is the network's depth or what the
filter lets through. Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from sdlmvs_colmap.evaluate import ranking_auc  # noqa: E402


def score(depth: np.ndarray, gt: np.ndarray, sigma: np.ndarray | None = None,
          confidence: np.ndarray | None = None) -> dict:
    m = gt > 0
    kept = m & (depth > 0)
    good = kept & (np.abs(depth - gt) < 0.5)
    fine = kept & (np.abs(depth - gt) < 0.1)
    out = {"n": int(m.sum()), "kept": float(kept.sum() / m.sum()),
           "within_0.5m": float(good.sum() / max(kept.sum(), 1)), "good": float(good.sum() / m.sum()),
           "within_0.1m": float(fine.sum() / max(kept.sum(), 1))}
    if sigma is not None:
        out["sigma_auc"] = ranking_auc(good[kept], -sigma[kept])
    if confidence is not None:
        out["confidence_auc"] = ranking_auc(good[kept], confidence[kept])
    return out


def pool(rows: list[dict]) -> dict:
    n = sum(r["n"] for r in rows)
    kept = sum(r["kept"] * r["n"] for r in rows)
    good = sum(r["good"] * r["n"] for r in rows)
    fine = sum(r["within_0.1m"] * r["kept"] * r["n"] for r in rows)
    out = {"photos": len(rows), "n": n, "kept": kept / n, "within_0.5m": good / max(kept, 1), "good": good / n,
           "within_0.1m": fine / max(kept, 1)}
    for key in ("sigma_auc", "confidence_auc"):
        scored = [r for r in rows if r.get(key) is not None]
        if scored:
            out[key] = sum(r[key] * r["n"] for r in scored) / sum(r["n"] for r in scored)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--works", type=Path, nargs="+", required=True, help="end_to_end.py --work folders, one flight")
    ap.add_argument("--every", type=int, default=4, help="score every N-th registered photo")
    ap.add_argument("--nadir-deg", type=float, default=10.0)
    args = ap.parse_args()

    import rasterio

    from slab_depth import dsm_raycast

    from sdlmvs_colmap.workspace import open_workspace

    flight = args.works[0] / "flight"
    with rasterio.open(flight / "dsm_gt.tif") as ds:
        dsm, transform = ds.read(1).astype(np.float64), ds.transform
    spaces = {w: {t: open_workspace(w / "out", depth_type=t) for t in ("photometric", "geometric")}
              for w in args.works}
    first = spaces[args.works[0]]["photometric"]
    offset = np.asarray(first.georef.offset, float)
    names = [v.name for v in first.views][:: args.every]
    truth, tilt = {}, {}
    for view in first.views:
        if view.name not in names:
            continue
        d = first.read_depth(view)
        h, w = d.shape
        K = view.K_at(w, h)
        near, far = 0.5 * float(d[d > 0].min()), 2.0 * float(d.max())
        truth[view.name] = dsm_raycast(K, view.cam_from_world, (w, h), dsm, transform, offset, near, far)
        axis = view.cam_from_world[2, :3]  # the camera's viewing direction in the world frame
        tilt[view.name] = float(np.degrees(np.arccos(min(1.0, abs(axis[2])))))
    result = {"works": [str(w) for w in args.works], "every": args.every, "nadir_deg": args.nadir_deg,
              "tilt_deg": tilt, "runs": {}}
    for work, by_type in spaces.items():
        run = {}
        for kind, ws in by_type.items():
            views = {v.name: v for v in ws.views}
            rows = {}
            for n in names:
                if n not in views:
                    continue
                d = ws.read_depth(views[n])
                extra = (ws.read_sigma(views[n], d.shape), ws.read_confidence(views[n], d.shape)) \
                    if kind == "photometric" else (None, None)
                rows[n] = score(d, truth[n], *extra)
            run[kind] = {"per_photo": rows, "pooled": {
                "all": pool(list(rows.values())),
                "nadir": pool([r for n, r in rows.items() if tilt[n] <= args.nadir_deg]),
                "oblique": pool([r for n, r in rows.items() if tilt[n] > args.nadir_deg])}}
        result["runs"][str(work)] = run
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
