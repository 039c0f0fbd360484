"""Which photos see each depth pixel of a finished run, against how right its depth is.

    nice -n 5 .venv/bin/python bench/source_coverage.py --work /tmp/e2e/B_rig --images IMG_0001.JPG IMG_0002.JPG

WORK is an ``end_to_end.py --work`` folder (``flight/dsm_gt.tif``, ``out/dense`` with the
registered model, the depth maps and ``stereo/patch-match.cfg``, ``out/georef.json``). No
network run: for each photo its photometric depth map (what fusion reads) and geometric one
(after densify's filter) are compared with ray-cast truth (``slab_depth.dsm_raycast``), and
every pixel is counted by how many of its sources, and of all the other photos, see its
true surface point (inside the frame; occlusions not counted). Prints JSON: per photo the
fractions within 0.5 m and kept by the filter, and pooled over the photos, per count of
sources and of photos, the fraction of pixels, within 0.5 m (raw), kept, and kept and
within 0.5 m.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from slab_depth import dsm_raycast, sources_seeing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--images", nargs="+", required=True)
    args = ap.parse_args()

    import pycolmap
    import rasterio

    from sdlmvs_colmap.densify import _views_from_model
    from sdlmvs_colmap.geometry import scale_centre_K
    from sdlmvs_colmap.io.colmap_bin import read_array

    dense = args.work / "out" / "dense"
    offset = np.array(json.loads((args.work / "out" / "georef.json").read_text())["offset"], float)
    with rasterio.open(args.work / "flight" / "dsm_gt.tif") as ds:
        dsm, transform = ds.read(1).astype(np.float64), ds.transform
    views = _views_from_model(pycolmap.Reconstruction(dense / "sparse"))
    lines = (dense / "stereo" / "patch-match.cfg").read_text().splitlines()
    sources = {lines[i]: [s.strip() for s in lines[i + 1].split(",")] for i in range(0, len(lines) - 1, 2)}
    per_image, pooled = {}, []
    for name in args.images:
        maps = dense / "stereo" / "depth_maps"
        raw = read_array(maps / f"{name}.photometric.bin")
        kept = read_array(maps / f"{name}.geometric.bin") > 0
        h, w = raw.shape

        def cam(g):
            return scale_centre_K(views[g].K, w / views[g].width, h / views[g].height), views[g].cam_from_world, (w, h)

        K, T, _ = cam(name)
        truth = dsm_raycast(K, T, (w, h), dsm, transform, offset, 1.0, 3000.0)
        valid = truth > 0
        good = np.abs(raw - truth) < 0.5
        n_src = sources_seeing(K, T, truth, [cam(g) for g in sources[name]])
        n_all = sources_seeing(K, T, truth, [cam(g) for g in views if g != name])
        per_image[name] = {"within_0.5m": float(good[valid].mean()), "kept": float(kept[valid].mean())}
        pooled.append([a[valid] for a in (good, kept, n_src, n_all)])
    good, kept, n_src, n_all = (np.concatenate([p[i] for p in pooled]) for i in range(4))

    def table(count, top):
        rows = {}
        for k in range(top + 1):
            s = count == k if k < top else count >= top
            if s.any():
                rows[f"{k}+" if k == top else str(k)] = {
                    "fraction": float(s.mean()), "within_0.5m": float(good[s].mean()),
                    "kept": float(kept[s].mean()), "kept_and_within_0.5m": float((kept & good)[s].mean()),
                    "mean_sources_seeing": float(n_src[s].mean()), "mean_photos_seeing": float(n_all[s].mean())}
        return rows

    print(json.dumps({"work": str(args.work), "images": args.images, "per_image": per_image,
                      "by_sources_seeing": table(n_src, max(len(v) for v in sources.values())),
                      "by_photos_seeing": table(n_all, 11)}, indent=1))


if __name__ == "__main__":
    main()
