"""Where a DSM is right: its cells split by what the truth has there and how the cell was made.

    nice -n 5 .venv/bin/python bench/dsm_breakdown.py --work /tmp/e2e/B_rig_pool [--dsm OTHER/dsm.tif]

WORK is an ``end_to_end.py --work`` folder (``flight/dsm_gt.tif``, ``inner_mask.tif``,
``out/dsm.tif`` and its ``_mask.tif``). On the truth's grid over the inner footprint, each
cell is "raised" when the true surface stands more than ``--raised`` metres above the ground
(the truth's grey opening with a ``--ground-window`` square: buildings and trees narrower
than that come off, slopes stay), else "ground"; and by the DSM's mask: nodata, measured or
filled, or measured by the DSM's support cloud only (nearest cell). Per class and state: share, share within 1 m, median |dz| and mean dz.
Raised cells are split once more by the truth's roughness (standard deviation over
``--rough-window`` cells): "raised_smooth" (below ``--rough`` metres: roofs) and
"raised_rough" (canopies, roof edges, small structures). ``by_cover`` splits the cells once
more by how many photos hold the true surface point in their frame (``flight/truth.json``'s
cameras, occlusion ignored, as the inner footprint's ``--min-cover`` counts them): the
footprint's rim, seen by a few tilted photos from far, against its core. Prints JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dsm_accuracy import camera_cover  # noqa: E402


def _onto(path: Path, grid, resampling) -> np.ndarray:
    import rasterio
    from rasterio.warp import reproject

    out = np.full((grid.height, grid.width), np.nan)
    with rasterio.open(path) as s:
        reproject(s.read(1).astype(np.float64), out, src_transform=s.transform, src_crs=s.crs,
                  src_nodata=s.nodata if s.nodata is not None else np.nan, dst_transform=grid.transform,
                  dst_crs=grid.crs, dst_nodata=np.nan, resampling=resampling)
    return out


def _stats(dz: np.ndarray, n_class: int) -> dict:
    """dz (N,) of a state's cells, NaN where the DSM has no height."""
    d = dz[np.isfinite(dz)]
    share = dz.size / max(n_class, 1)
    if d.size == 0:
        return {"share": share, "within_1m": 0.0 if dz.size else None, "median_abs_dz": None, "mean_dz": None}
    return {"share": share, "within_1m": float(np.mean(np.abs(d) < 1.0)),
            "median_abs_dz": float(np.median(np.abs(d))), "mean_dz": float(np.mean(d))}


COVER_BANDS = ((0, 4), (5, 7), (8, 11), (12, 19), (20, None))


def cover_bands(cover: np.ndarray):
    """(label, mask) of each non-empty :data:`COVER_BANDS` band of a camera-cover count array."""
    for lo, hi in COVER_BANDS:
        band = (cover >= lo) & ((cover <= hi) if hi is not None else True)
        if band.any():
            yield (f"{lo}-{hi}" if hi is not None else f"{lo}+"), band


def mean_or_none(values: np.ndarray, sel: np.ndarray) -> float | None:
    """Mean of ``values[sel]``, None where ``sel`` selects nothing."""
    return float(values[sel].mean()) if sel.any() else None


def breakdown(work: Path, dsm: Path, raised_m: float = 2.5, ground_window_m: float = 40.0,
              rough_m: float = 0.3, rough_window: int = 5) -> dict:
    """The JSON of this bench for ``dsm`` on the run ``work``."""
    import rasterio
    from rasterio.enums import Resampling
    from scipy import ndimage

    with rasterio.open(work / "flight" / "dsm_gt.tif") as gt:
        g = gt.read(1).astype(np.float64)
        if gt.nodata is not None:
            g[g == gt.nodata] = np.nan
        pred = _onto(dsm, gt, Resampling.nearest)
        state = _onto(dsm.with_name(dsm.stem + "_mask.tif"), gt, Resampling.nearest)
        inner = _onto(work / "inner_mask.tif", gt, Resampling.nearest)
        transform = gt.transform
    cell = transform.a
    region = np.isfinite(g) & (inner > 0)
    dz = pred - g
    ok = np.abs(np.where(np.isfinite(dz), dz, np.inf)) < 1.0
    ground = ndimage.grey_opening(np.where(np.isfinite(g), g, np.nanmin(g)), size=max(3, int(ground_window_m / cell)))
    raised = g - ground > raised_m
    filled_g = np.where(np.isfinite(g), g, ground)
    mean = ndimage.uniform_filter(filled_g, rough_window)
    rough = np.sqrt(np.maximum(ndimage.uniform_filter(filled_g ** 2, rough_window) - mean ** 2, 0)) >= rough_m
    out = {"work": str(work), "dsm": str(dsm), "raised_m": raised_m, "ground_window_m": ground_window_m,
           "rough_m": rough_m, "rough_window": rough_window, "cells": int(region.sum())}
    for name, cls in (("ground", region & ~raised), ("raised", region & raised),
                      ("raised_smooth", region & raised & ~rough), ("raised_rough", region & raised & rough)):
        n = int(cls.sum())
        row = {"share": n / max(int(region.sum()), 1), "within_1m": float(np.mean(ok[cls]))}
        for sname, sel in (("nodata", ~(state > 0)), ("measured", state == 1), ("filled", state == 2),
                           ("supported", state == 3)):
            row[sname] = _stats(dz[cls & sel], n)
        out[name] = row
    truth_json = work / "flight" / "truth.json"
    if truth_json.exists():
        cover = camera_cover(json.loads(truth_json.read_text()), transform, np.where(np.isfinite(g), g, 0.0))
        measured = np.isin(state, (1, 3))
        out["by_cover"] = {label: {
            "share": float(sel.sum() / max(int(region.sum()), 1)), "within_1m": float(ok[sel].mean()),
            "measured": float(measured[sel].mean()),
            "measured_within_1m": mean_or_none(ok, sel & measured),
            "filled_within_1m": mean_or_none(ok, sel & (state == 2)),
            "raised": float(raised[sel].mean()),
            "raised_within_1m": mean_or_none(ok, sel & raised)} for label, sel in cover_bands(np.where(region, cover, -1))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--dsm", type=Path, default=None, help="default: WORK/out/dsm.tif")
    ap.add_argument("--raised", type=float, default=2.5, help="m above the ground that count as raised")
    ap.add_argument("--ground-window", type=float, default=40.0, help="m, the truth's opening window")
    ap.add_argument("--rough", type=float, default=0.3, help="m, the truth's local std above which a raised cell is rough")
    ap.add_argument("--rough-window", type=int, default=5, help="cells, the roughness window")
    args = ap.parse_args()
    print(json.dumps(breakdown(args.work, args.dsm or args.work / "out" / "dsm.tif", args.raised,
                               args.ground_window, args.rough, args.rough_window), indent=1))


if __name__ == "__main__":
    main()
