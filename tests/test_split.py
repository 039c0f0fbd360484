"""Split-merge of large flights (split.py): block planning, alignment, and a tiny flight
split into two blocks that must give one continuous DSM."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from sdlmvs_colmap.split import (Sim3, SplitOptions, _owners, _robust_similarity, plan_blocks_gps,
                                 plan_blocks_graph)


def _grid(rows: int, cols: int, dx: float = 20.0, dy: float = 12.0, noise: float = 0.8, seed: int = 0):
    """A serpentine survey's photo positions (GPS noise added) and names."""
    rng = np.random.default_rng(seed)
    xy = np.array([(c * dx, r * dy) for c in range(cols) for r in range(rows)], float)
    xy += rng.normal(0, noise, xy.shape)
    return [f"IMG_{i:04d}.JPG" for i in range(len(xy))], xy


@pytest.mark.parametrize("n_per_block", [10, 17, 40])
def test_gps_plan_covers_every_photo_once_in_a_core_and_respects_the_size(n_per_block):
    names, xy = _grid(12, 10)
    blocks = plan_blocks_gps(names, xy, n_per_block, margin=25.0)
    assert len(blocks) == int(np.ceil(len(names) / n_per_block))
    cores = [n for b in blocks for n in b.core]
    assert sorted(cores) == sorted(names)  # every photo in exactly one core
    for b in blocks:
        assert len(b.core) <= n_per_block
        assert set(b.core) <= set(b.images)
    # The core rectangles tile the plane: each photo's position lies in its own block's core only.
    index = {n: i for i, n in enumerate(names)}
    own = _owners(xy, blocks, None)
    for k, b in enumerate(blocks):
        assert all(own[index[n]] == k for n in b.core)


def test_gps_plan_overlaps_neighbours_by_the_margin():
    names, xy = _grid(12, 10)
    blocks = plan_blocks_gps(names, xy, 40, margin=25.0)
    pos = dict(zip(names, xy))
    for b in blocks:
        x0, y0, x1, y1 = b.rect
        extra = set(b.images) - set(b.core)
        assert extra, f"{b.name} has no overlap photos"
        for n in extra:  # overlap photos lie outside the core, within the margin of it
            x, y = pos[n]
            assert not (x0 <= x < x1 and y0 <= y < y1)
            assert x0 - 25 <= x < x1 + 25 and y0 - 25 <= y < y1 + 25
    # Neighbouring blocks share photos (what alignment needs): the share graph is connected.
    shared = {(a, b) for a in range(len(blocks)) for b in range(len(blocks))
              if a != b and set(blocks[a].images) & set(blocks[b].images)}
    seen, todo = {0}, [0]
    while todo:
        a = todo.pop()
        for (p, q) in shared:
            if p == a and q not in seen:
                seen.add(q)
                todo.append(q)
    assert seen == set(range(len(blocks)))
    # No margin, no overlap.
    assert all(set(b.images) == set(b.core) for b in plan_blocks_gps(names, xy, 40, margin=0.0))


def test_gps_plan_is_deterministic_and_independent_of_the_input_order():
    names, xy = _grid(9, 8, seed=3)
    a = plan_blocks_gps(names, xy, 20, 30.0)
    perm = np.random.default_rng(1).permutation(len(names))
    b = plan_blocks_gps([names[i] for i in perm], xy[perm], 20, 30.0)
    assert [(x.name, x.core, x.images, x.rect) for x in a] == [(x.name, x.core, x.images, x.rect) for x in b]


def test_gps_plan_cuts_between_rows_not_through_them():
    # 6 lines along y, 10 photos each; 2 blocks: the cut must fall between two lines (x gap).
    names, xy = _grid(10, 6, dx=40.0, dy=12.0, noise=0.8)
    blocks = plan_blocks_gps(names, xy, 30, 0.0)
    cols = {n: int(round(x / 40.0)) for n, (x, _) in zip(names, xy)}
    for b in blocks:
        lines = {cols[n] for n in b.core}
        assert all(sum(cols[n] == c for n in b.core) == 10 for c in lines)  # whole lines per core


def test_graph_plan_separates_two_clusters_and_grows_an_overlap():
    # Two chains of 12 photos linked by one weak bridge: the cut must go through the bridge.
    n = 24
    W = np.zeros((n, n))
    for i in range(n - 1):
        W[i, i + 1] = W[i + 1, i] = 200.0
        if i + 2 < n:
            W[i, i + 2] = W[i + 2, i] = 80.0
    W[11, 12] = W[12, 11] = 5.0
    W[10, 12] = W[12, 10] = W[11, 13] = W[13, 11] = 0.0
    names = [f"P{i:02d}.jpg" for i in range(n)]
    blocks = plan_blocks_graph(names, W, 12, overlap=0.25)
    assert sorted(sorted(b.core) for b in blocks) == [names[:12], names[12:]]
    for b in blocks:
        extra = set(b.images) - set(b.core)
        assert 1 <= len(extra) <= 3
    assert plan_blocks_graph(names, W, 12, 0.25)[0].images == blocks[0].images


def test_plan_rejects_a_silly_block_size():
    from sdlmvs_colmap.errors import SdlmvsError

    names, xy = _grid(3, 3)
    with pytest.raises(SdlmvsError, match="at least 2 photos"):
        plan_blocks_gps(names, xy, 1, 10.0)


def test_robust_similarity_recovers_a_block_offset_despite_outliers():
    rng = np.random.default_rng(0)
    src = rng.uniform(-50, 50, (300, 3)) * [1, 1, 0.2]
    a = np.radians(0.3)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    true = Sim3(1.002, R, np.array([0.8, -0.4, 1.3]))
    dst = true.apply(src) + rng.normal(0, 0.01, src.shape)
    dst[:20] += rng.normal(0, 5, (20, 3))  # wrong correspondences
    sim, keep = _robust_similarity(src, dst, SplitOptions())
    assert keep[20:].mean() > 0.95 and keep[:20].mean() < 0.3
    probe = rng.uniform(-50, 50, (10, 3))
    assert np.abs(sim.apply(probe) - true.apply(probe)).max() < 0.02


@pytest.fixture(scope="module")
def split_run(tmp_path_factory):
    """A 20-photo 400 x 300 flight (3 lines), reconstructed with --split 10: 2 blocks of
    10 core photos, each with a 30 m margin (about 1.5 photos along each line)."""
    from sdlmvs_colmap.reconstruct import reconstruct
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    root = tmp_path_factory.mktemp("split")
    write_flight(root / "flight", FlightOptions(n_images=20, width=400, height=300, seed=3))
    out = root / "out"
    report = reconstruct(root / "flight" / "images", out, _opts()).report
    return root, out, report


def _opts():
    from sdlmvs_colmap.reconstruct import ReconstructOptions

    from sdlmvs_colmap.sfm import SfmOptions

    # The synthetic camera's EXIF focal length is exact: kept fixed, as a calibrated camera's
    # (self-calibrated 14-photo nadir blocks drift by percents in focal length, and so in height).
    return ReconstructOptions(max_size=400, views=3, split=10, device="cpu", split_options=SplitOptions(overlap_m=30.0),
                              sfm=SfmOptions(refine_intrinsics=False))


@pytest.mark.slow
def test_split_merge_gives_one_continuous_dsm(split_run):
    """Two blocks, one DSM: no gap and no step along the seam between the blocks' core areas."""
    import rasterio

    root, out, report = split_run
    blocks = json.loads((out / "blocks.json").read_text())
    assert [b["name"] for b in blocks["blocks"]] == ["b00", "b01"]
    shared = set(blocks["blocks"][0]["images"]) & set(blocks["blocks"][1]["images"])
    assert 3 <= len(shared) < 20 - 4  # a real split: overlap, but neither block holds the whole flight
    for b in blocks["blocks"]:
        assert b["registered"] == len(b["images"])
    assert blocks["blocks"][1 - [b["alignment"].get("reference", False) for b in blocks["blocks"]].index(True)][
        "alignment"]["after"]["rms_m"] < 0.5
    assert json.loads((out / "georef.json").read_text())["crs"].startswith("EPSG:326")
    for rel in ("dsm.tif", "fused.laz", "tiles/tile_00.laz", "tiles/tile_01.laz", "tiles/tile_00.tif",
                "tiles/tile_01.tif", "report.json"):
        assert (out / rel).is_file(), rel

    # The seam: the boundary between the two core rectangles (one shared edge).
    r0, r1 = (b["core_rect"] for b in blocks["blocks"])
    axis = next(i for i in range(2) if r0[i + 2] is not None and r0[i + 2] == r1[i]
                or r1[i + 2] is not None and r1[i + 2] == r0[i])
    cut = r0[axis + 2] if r0[axis + 2] is not None and r0[axis + 2] == r1[axis] else r1[axis + 2]

    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.overviews(1), "the merged DSM is a COG with overviews"
        z = ds.read(1, masked=True)
        T = ds.transform
        rows, cols = z.shape
        xs = T.c + (np.arange(cols) + 0.5) * T.a
        ys = T.f + (np.arange(rows) + 0.5) * T.e
    valid = ~np.ma.getmaskarray(z)
    coord = xs if axis == 0 else ys
    dist = coord - cut  # signed distance of each column (axis 0) or row (axis 1) from the seam
    near = np.abs(dist) < 3.0
    mid = (np.abs(dist) > 15) & (np.abs(dist) < 40)
    along = valid[:, near] if axis == 0 else valid[near, :]
    away = valid[:, mid] if axis == 0 else valid[mid, :]
    # Only the cross-section where the DSM has data at all (the flight's width).
    span = (valid.any(1) if axis == 0 else valid.any(0))
    along = along[span] if axis == 0 else along[:, span]
    away = away[span] if axis == 0 else away[:, span]
    assert along.mean() > 0.9 * away.mean() and along.mean() > 0.8, (along.mean(), away.mean())

    # No height step across the seam: the cells just either side agree about as well as two
    # neighbouring columns elsewhere.
    def step(lo, hi):
        a = (z[:, (dist > lo) & (dist < hi)] if axis == 0 else z[(dist > lo) & (dist < hi), :])
        b = (z[:, (dist > -hi) & (dist < -lo)] if axis == 0 else z[(dist > -hi) & (dist < -lo), :])
        return float(np.ma.median(np.ma.abs(np.ma.median(a, axis=1 - axis) - np.ma.median(b, axis=1 - axis))))

    at_seam, elsewhere = step(0, 2), step(20, 22)
    assert at_seam < max(0.3, 2 * elsewhere), (at_seam, elsewhere)
    assert blocks["seams"]["n_cells"] > 1000 and blocks["seams"]["median_abs_dz_m"] < 0.3

    # Against the truth inside the cameras' rectangle (well seen by both blocks' photos),
    # after eval-dsm's bias/shift search (consumer GPS altitudes leave a vertical offset): the
    # merged DSM covers what both blocks cover and is as accurate as each block's own DSM.
    from sdlmvs_colmap.eval_dsm import EvalOptions, eval_dsm

    truth = json.loads((root / "flight" / "truth.json").read_text())
    utm = np.array([im["utm"] for im in truth["images"]])
    with rasterio.open(root / "flight" / "dsm_gt.tif") as gt:
        profile = {**gt.profile, "dtype": "uint8", "nodata": 0}
        rr, cc = np.mgrid[0:gt.height, 0:gt.width]
        gx, gy = rasterio.transform.xy(gt.transform, rr.ravel(), cc.ravel())
    gx, gy = np.asarray(gx).reshape(rr.shape), np.asarray(gy).reshape(rr.shape)
    inside = ((gx > utm[:, 0].min()) & (gx < utm[:, 0].max()) & (gy > utm[:, 1].min()) & (gy < utm[:, 1].max()))
    with rasterio.open(root / "mask.tif", "w", **profile) as m:
        m.write(inside.astype(np.uint8), 1)
    ev = {p: eval_dsm(out / p, root / "flight" / "dsm_gt.tif", EvalOptions(mask=root / "mask.tif", align=True))
          for p in ("dsm.tif", "blocks/b00/dsm_block.tif", "blocks/b01/dsm_block.tif")}
    merged, own = ev["dsm.tif"], [ev["blocks/b00/dsm_block.tif"], ev["blocks/b01/dsm_block.tif"]]
    assert merged["n_compared"] > 0.9 * merged["n_region"]
    # each block alone covers less: b01 (15 of the 20 photos) covers 84 % of the region, the
    # merged DSM all of it (session 34's default)
    assert all(merged["n_compared"] > 1.1 * e["n_compared"] for e in own)
    assert merged["median_abs_dz"] < 1.1 * max(e["median_abs_dz"] for e in own) + 0.02, ev
    assert report["split"] and len(report["blocks"]) == 2 and report["dsm"]["shape"][0] > 100


@pytest.mark.slow
def test_split_rerun_resumes(split_run):
    from sdlmvs_colmap.reconstruct import reconstruct

    root, out, _ = split_run
    before = (out / "dsm.tif").stat().st_mtime_ns, (out / "blocks" / "b00" / "fused.ply").stat().st_mtime_ns
    reconstruct(root / "flight" / "images", out, _opts())
    assert ((out / "dsm.tif").stat().st_mtime_ns, (out / "blocks" / "b00" / "fused.ply").stat().st_mtime_ns) == before


@pytest.mark.slow
def test_view_graph_blocks_are_compact_on_the_ground(tiny_flight, tmp_path):
    """Without GPS the plan comes from the matches: its cores must still be contiguous areas."""
    from sdlmvs_colmap.sfm import SfmOptions
    from sdlmvs_colmap.split import view_graph

    names, W = view_graph(tiny_flight / "images", tmp_path / "plan", SfmOptions(max_image_size=640))
    assert len(names) == 12 and (W > 0).sum() >= 2 * 11  # every photo matched to some other
    blocks = plan_blocks_graph(names, W, 6, overlap=0.5)
    assert sorted(n for b in blocks for n in b.core) == sorted(names)
    truth = json.loads((tiny_flight / "truth.json").read_text())
    pos = {im["name"]: np.array(im["utm"][:2]) for im in truth["images"]}
    a, b = (np.array([pos[n] for n in blk.core]) for blk in blocks)
    within = np.mean([np.linalg.norm(p - q) for c in (a, b) for p in c for q in c if p is not q])
    between = np.mean([np.linalg.norm(p - q) for p in a for q in b])
    assert between > 1.3 * within, (within, between)
    for blk in blocks:
        assert set(blk.images) - set(blk.core)  # grown by matched neighbours


def test_cli_split_needs_two_photos_per_block(tmp_path):
    import subprocess
    import sys

    from PIL import Image

    (tmp_path / "p").mkdir()
    for i in range(3):
        Image.new("RGB", (64, 48), (i * 40, 90, 20)).save(tmp_path / "p" / f"{i}.jpg")
    proc = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "reconstruct", str(tmp_path / "p"), "-o",
                           str(tmp_path / "out"), "--split", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "sdlmvs: error: --split takes the number of photos per block" in proc.stderr
    assert not (tmp_path / "out").exists()  # checked before anything is written


# ------------------------------------------------------------------ exact-data split-merge (fast)
#
# The analytic scene of _dense_fixture (ground + one box building) photographed by a 7 x 3
# grid of nadir cameras; sfm, undistort and densify are replaced by exact poses and ray-cast
# depth maps, and each block gets its own georef offset and its own registration error (as
# independent GPS registrations do), so plan, alignment, fusion, tiles and merge run for real.

SHIFT_LEFT = np.array([0.6, -0.4, 0.5])  # the western block's registration error (m)


@dataclass
class _FakeSfm:
    n_images: int
    n_registered: int
    unregistered: list = field(default_factory=list)


def _fake_stages(monkeypatch, centres: dict[str, tuple[float, float]], shifts: dict[str, np.ndarray],
                 gps: bool = True):
    import cv2
    import pycolmap
    from _dense_fixture import EPSG, OFFSET, nadir_pose, raycast, texture

    from sdlmvs_colmap import densify as densify_mod
    from sdlmvs_colmap import sfm as sfm_mod
    from sdlmvs_colmap import split as split_mod
    from sdlmvs_colmap import undistort as undistort_mod
    from sdlmvs_colmap.geometry import centre_to_colmap_K
    from sdlmvs_colmap.io.colmap_bin import write_array

    sfm_crs: list = []  # the CRS each block's sfm was told to use
    width, height, focal = 160, 120, 120.0
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    off = np.array(OFFSET if gps else (0, 0, 0), float)
    crs = f"EPSG:{EPSG}" if gps else None

    def positions(files):
        names = sorted(f.name for f in files)
        if not gps:
            return names, None, None
        return names, np.array([centres[n] for n in names]) + off[:2], crs

    def graph(images, work, sfm_opts):  # matches fall off with the distance between photos
        names = sorted(centres)
        xy = np.array([centres[n] for n in names])
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        return names, np.where(d < 25, 500 * np.exp(-d / 10), 0)

    def block_frame(ws):
        k = int(ws.name[1:])
        offset_k = off + (np.array([3 * k, -2 * k, 0.0]) if gps else 0)  # every block its own integer offset
        names = sorted(p.name for p in (ws / "photos").iterdir())
        d = shifts[ws.name]
        # block local x_b = world - offset_k with the block's registration error d:
        # x_b = x_true_local + OFFSET - offset_k - d, so x_true_local = x_b - c.
        c = off - offset_k - d
        return names, offset_k, c

    def model(names, c):
        rec = pycolmap.Reconstruction()
        Kc = centre_to_colmap_K(K)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=width, height=height,
                                                        params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]], camera_id=1))
        shift = np.eye(4)
        shift[:3, 3] = -c
        for i, nm in enumerate(names):
            T = nadir_pose(*centres[nm]) @ shift  # cam_from_block
            rec.add_image_with_trivial_frame(pycolmap.Image(name=nm, camera_id=1, image_id=i + 1),
                                             pycolmap.Rigid3d(T[:3]))
        return rec

    def fake_sfm(images, ws, opts):
        sfm_crs.append(opts.georef.crs)
        names, offset_k, c = block_frame(ws)
        (ws / "sparse").mkdir(parents=True, exist_ok=True)
        model(names, c).write(str(ws / "sparse"))
        (ws / "georef.json").write_text(json.dumps({"crs": crs, "offset": [int(v) for v in offset_k],
                                                    "method": "test", "residual_m": 0.0,
                                                    **({} if gps else {"frame": "local-levelled"})}))
        return _FakeSfm(len(names), len(names))

    def fake_undistort(ws, opts):
        names, _, c = block_frame(ws)
        dense = ws / "dense"
        for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps", "stereo/confidence_maps",
                    "stereo/sigma_maps"):
            (dense / sub).mkdir(parents=True, exist_ok=True)
        model(names, c).write(str(dense / "sparse"))
        for nm in names:
            T = nadir_pose(*centres[nm])
            depth, pts, n_world = raycast(K, T, width, height)
            cv2.imwrite(str(dense / "images" / nm), texture(pts)[..., ::-1])
            st = dense / "stereo"
            write_array(st / "depth_maps" / f"{nm}.geometric.bin", depth)
            write_array(st / "normal_maps" / f"{nm}.geometric.bin", (n_world @ T[:3, :3].T).astype(np.float32))
            write_array(st / "confidence_maps" / f"{nm}.bin", np.full((height, width), 0.9, np.float32))
            write_array(st / "sigma_maps" / f"{nm}.bin", np.full((height, width), 0.05, np.float32))
        return {"images": len(names)}

    monkeypatch.setattr(split_mod, "photo_positions", positions)
    monkeypatch.setattr(split_mod, "view_graph", graph)
    monkeypatch.setattr(sfm_mod, "run_sfm", fake_sfm)
    monkeypatch.setattr(undistort_mod, "undistort", fake_undistort)
    monkeypatch.setattr(densify_mod, "densify", lambda ws, opts: {"n_images": 0})
    return sfm_crs


@pytest.fixture
def exact_flight(tmp_path):
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    centres = {}
    for i, (x, y) in enumerate((x, y) for x in np.arange(-30.0, 31.0, 10.0) for y in (-10.0, 0.0, 10.0)):
        centres[f"img_{i:02d}.png"] = (x, y)
        Image.new("RGB", (160, 120), (90, 90, 90)).save(photos / f"img_{i:02d}.png")
    return photos, centres


def test_split_merge_of_exact_blocks_is_seamless(exact_flight, tmp_path, monkeypatch):
    import laspy
    import rasterio
    from _dense_fixture import EPSG, OFFSET, gt_height

    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct

    photos, centres = exact_flight
    # Block b00 is the western one (plan order: north to south, then west to east).
    sfm_crs = _fake_stages(monkeypatch, centres, {"b00": SHIFT_LEFT, "b01": np.zeros(3)})
    out = tmp_path / "out"
    opts = ReconstructOptions(weights=None, device="cpu", dsm_gsd=0.5, split=12,
                              split_options=SplitOptions(overlap_m=15.0))
    report = reconstruct(photos, out, opts).report
    assert sfm_crs == [f"EPSG:{EPSG}"] * 2  # the flight's zone for every block, even across a zone border
    doc = json.loads((out / "blocks.json").read_text())
    b0, b1 = doc["blocks"]
    assert b0["core_rect"][2] == pytest.approx(OFFSET[0] - 5.0) and b1["core_rect"][0] == b0["core_rect"][2]
    assert len(b0["core"]) == 9 and len(b1["core"]) == 12
    assert len(set(b0["images"]) & set(b1["images"])) == 9  # the columns x = -20, -10, 0
    assert json.loads((out / "georef.json").read_text())["offset"] == [int(v) for v in np.median(
        [np.array(OFFSET) + [0, 0, 0], np.array(OFFSET) + [3, -2, 0]], axis=0).round()]

    with rasterio.open(out / "dsm.tif") as ds:
        z = ds.read(1, masked=True)
        T = ds.transform
        gsd = T.a
        xs = T.c + (np.arange(z.shape[1]) + 0.5) * gsd
        ys = T.f + (np.arange(z.shape[0]) + 0.5) * T.e
    for tile in ("tile_00.tif", "tile_01.tif"):  # tiles on the merged grid: origins on whole cells
        with rasterio.open(out / "tiles" / tile) as t:
            assert t.res == (gsd, gsd)
            assert ((t.transform.c - T.c) / gsd) == pytest.approx(round((t.transform.c - T.c) / gsd), abs=1e-6)
    # The merged datum is the mean of the blocks' GPS registrations over their cameras:
    # b00's 12 photos carry its error, b01's 18 none, so the merged frame = truth - 0.4 x error.
    e = 12 / 30 * SHIFT_LEFT
    assert np.allclose(json.loads((out / "georef.json").read_text())["datum_shift_m"], -e, atol=0.01)
    X, Y = np.meshgrid(xs - OFFSET[0] + e[0], ys - OFFSET[1] + e[1])
    truth = gt_height(X, Y) + OFFSET[2] - e[2]
    seam_x = -5.0
    interior = (np.abs(Y) < 15) & (X > -35) & (X < 35)
    near = interior & (np.abs(X - seam_x) < 2.0)
    away = interior & (np.abs(X - seam_x) > 10)
    valid = ~np.ma.getmaskarray(z)
    assert valid[near].mean() > 0.95 and valid[near].mean() >= valid[away].mean() - 0.05
    dz = np.abs(z.filled(np.nan) - truth)
    # Heights right at the seam are as exact as elsewhere (roof edges aside): no 0.5 m step.
    flat = interior & (np.abs(gt_height(X + gsd, Y) - gt_height(X - gsd, Y)) == 0) \
        & (np.abs(gt_height(X, Y + gsd) - gt_height(X, Y - gsd)) == 0)
    assert np.nanmedian(dz[near & flat]) < 0.05 and np.nanpercentile(dz[near & flat], 90) < 0.15
    assert np.nanmedian(dz[away & flat]) < 0.05

    # LAZ tiles hold their own core only; fused.laz is all of them, in the CRS.
    seam_world = OFFSET[0] + seam_x
    n = 0
    for k, side in ((0, -1), (1, 1)):
        las = laspy.read(out / "tiles" / f"tile_{k:02d}.laz")
        assert len(las.x) > 1000 and np.all(side * (np.asarray(las.x) - seam_world) >= -1e-3)
        n += len(las.x)
    merged = laspy.read(out / "fused.laz")
    assert len(merged.x) == n == report["points"] and merged.header.parse_crs() is not None
    assert report["split"] and [b["name"] for b in report["blocks"]] == ["b00", "b01"]

    # Mesh tiles: each block's mesh cut to its core (triangle centres on its side of the seam),
    # in the merged frame, and all of them in mesh.ply.
    import open3d as o3d

    offset = np.array(json.loads((out / "georef.json").read_text())["offset"], float)
    n_tri = 0
    for k, side in ((0, -1), (1, 1)):
        tri = o3d.io.read_triangle_mesh(str(out / "tiles" / f"mesh_{k:02d}.ply"))
        v = np.asarray(tri.vertices)
        c = v[np.asarray(tri.triangles)].mean(axis=1) + offset
        assert len(c) > 500 and np.all(side * (c[:, 0] - seam_world) >= -1e-6)
        n_tri += len(c)
        flat_c = c[np.abs(c[:, 1] - OFFSET[1]) < 15]
        h = gt_height(flat_c[:, 0] - OFFSET[0] + e[0], flat_c[:, 1] - OFFSET[1] + e[1]) + OFFSET[2] - e[2]
        assert np.median(np.abs(flat_c[:, 2] - h)) < 0.1  # on the true surface, in the merged datum
    whole = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(whole.triangles) == n_tri == report["mesh"]["triangles"] and (out / "mesh.glb").exists()
    assert "mesh.ply" in report["products"]
    assert "<svg" in (out / "report.html").read_text() and "report.html" in report["products"]

    # b01 (more photos) is the reference; b00 is moved onto it by its registration error.
    assert b1["alignment"] == {"reference": True}
    assert b0["alignment"]["before"]["rms_m"] == pytest.approx(np.linalg.norm(SHIFT_LEFT), abs=0.01)
    assert b0["alignment"]["after"]["rms_m"] < 0.005
    assert np.allclose(np.array(b0["alignment"]["shift_m"]), SHIFT_LEFT, atol=0.01)
    assert doc["seams"]["n_cells"] > 500 and doc["seams"]["median_abs_dz_m"] < 0.02


def test_split_merge_without_the_merged_laz_keeps_the_tiles(exact_flight, tmp_path, monkeypatch):
    import laspy

    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct

    photos, centres = exact_flight
    _fake_stages(monkeypatch, centres, {"b00": SHIFT_LEFT, "b01": np.zeros(3)})
    out = tmp_path / "out"
    report = reconstruct(photos, out, ReconstructOptions(weights=None, device="cpu", dsm_gsd=0.5, split=12,
                         split_options=SplitOptions(overlap_m=15.0, merged_laz=False))).report
    assert not (out / "fused.laz").exists() and "fused.laz" not in report["products"]
    tiles = sorted((out / "tiles").glob("tile_*.laz"))
    assert len(tiles) == 2 and sum(len(laspy.read(t).x) for t in tiles) == report["points"] > 2000
    assert (out / "dsm.tif").exists()


def test_split_merge_without_gps_uses_the_view_graph_and_one_local_frame(exact_flight, tmp_path, monkeypatch):
    """No GPS: blocks from the view graph, each block in its own frame, put into the
    reference block's by the similarity alone; products without CRS (PLY tiles, no LAZ)."""
    import rasterio
    from _dense_fixture import gt_height

    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct

    photos, centres = exact_flight
    _fake_stages(monkeypatch, centres, {"b00": np.array([0.0, 0.0, 0.0]), "b01": np.array([-0.7, 0.3, 0.6])},
                 gps=False)
    out = tmp_path / "out"
    report = reconstruct(photos, out, ReconstructOptions(weights=None, device="cpu", dsm_gsd=0.5, split=12)).report
    doc = json.loads((out / "blocks.json").read_text())
    assert doc["method"] == "view-graph" and all(b["core_rect"] is None for b in doc["blocks"])
    assert sorted(n for b in doc["blocks"] for n in b["core"]) == sorted(centres)
    moved = [b for b in doc["blocks"] if not b["alignment"].get("reference")]
    assert len(moved) == 1 and moved[0]["alignment"]["after"]["rms_m"] < 0.005
    assert moved[0]["alignment"]["before"]["rms_m"] > 0.5
    assert report["georef"]["crs"] is None and report["dsm"]["crs"] is None
    assert not (out / "fused.laz").exists() and len(list((out / "tiles").glob("tile_*.ply"))) == 2
    # The merged frame is the reference block's; heights match the scene there.
    d_ref = np.zeros(3) if doc["blocks"][0]["alignment"].get("reference") else np.array([-0.7, 0.3, 0.6])
    with rasterio.open(out / "dsm.tif") as ds:
        assert ds.crs is None
        z = ds.read(1, masked=True)
        T = ds.transform
    xs = T.c + (np.arange(z.shape[1]) + 0.5) * T.a + d_ref[0]
    ys = T.f + (np.arange(z.shape[0]) + 0.5) * T.e + d_ref[1]
    X, Y = np.meshgrid(xs, ys)
    inner = (np.abs(X) < 35) & (np.abs(Y) < 15)
    assert (~np.ma.getmaskarray(z))[inner].mean() > 0.95
    dz = np.abs(z.filled(np.nan) + d_ref[2] - gt_height(X, Y))
    assert np.nanmedian(dz[inner]) < 0.05


def test_small_flight_without_split_takes_the_usual_path(exact_flight, tmp_path, monkeypatch):
    from sdlmvs_colmap import reconstruct as rc
    from sdlmvs_colmap import split as split_mod

    photos, _ = exact_flight
    calls = []
    monkeypatch.setattr(rc, "_run_stages", lambda *a: calls.append("usual") or {})
    monkeypatch.setattr(split_mod, "run_split", lambda *a: calls.append("split") or {})
    rc.reconstruct(photos, tmp_path / "a", rc.ReconstructOptions(weights=None, device="cpu", split=21))
    rc.reconstruct(photos, tmp_path / "b", rc.ReconstructOptions(weights=None, device="cpu"))
    rc.reconstruct(photos, tmp_path / "c", rc.ReconstructOptions(weights=None, device="cpu", split=20))
    assert calls == ["usual", "usual", "split"]
