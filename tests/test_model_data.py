"""The torch dataset keeps WHU cameras consistent: GT depth of the reference, back-projected
with the dataset's K / cam_from_world and projected into a source, lands on that source's
surface (checked against the source's own GT depth), also after random crops."""
import numpy as np
import pytest

from sdlmvs_colmap.geometry import backproject, project
from sdlmvs_colmap.io import whu
from sdlmvs_colmap.model.data import DataOptions, WhuDataset



@pytest.mark.parametrize("crop", [None, (128, 64)])
def test_cameras_reproject_ground_truth(tiny_whu, crop):
    ds = WhuDataset(tiny_whu, DataOptions(views=3, crop=crop, random_crop=crop is not None, jitter=True, seed=5))
    item = ds[1]
    sample = ds.samples[1]
    K = item["intrinsics"].double().numpy()
    T = item["cam_from_world"].double().numpy()
    depth = item["depth"].numpy()
    H, W = depth.shape
    assert item["images"].shape == (3, 3, H, W)
    assert 0 <= float(item["images"].min()) and float(item["images"].max()) <= 1
    full_src_depth = whu.read_depth(sample.depths[1])
    src_cam = whu.read_camera(sample.cams[1])
    pts = backproject(depth.astype(np.float64), K[0], T[0])
    ok = np.isfinite(pts[..., 0])
    # project with the *uncropped* source camera (its K from the file) and look up its GT
    u, v, z = project(pts[ok], src_cam.K, src_cam.cam_from_world)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = (ui >= 0) & (ui < full_src_depth.shape[1]) & (vi >= 0) & (vi < full_src_depth.shape[0])
    gt_src = full_src_depth[vi[inside], ui[inside]]
    err = np.abs(gt_src - z[inside])[gt_src > 0]
    assert err.size > 0.1 * depth.size
    assert np.median(err) < 0.05          # metres: same surface (occlusions make the tail)
    # and the cropped source K describes the cropped source image: same projection minus offset
    uc, vc, _ = project(pts[ok], K[1], T[1])
    shift_u, shift_v = np.median(u - uc), np.median(v - vc)
    assert shift_u == pytest.approx(round(shift_u), abs=1e-3) and shift_v == pytest.approx(round(shift_v), abs=1e-3)
    assert np.allclose(T[1], src_cam.cam_from_world, atol=1e-4)


def test_jitter_and_crops_are_deterministic(tiny_whu):
    opts = DataOptions(views=3, crop=(128, 64), random_crop=True, jitter=True, seed=1)
    a, b = WhuDataset(tiny_whu, opts)[0], WhuDataset(tiny_whu, opts)[0]
    assert (a["images"] == b["images"]).all() and (a["intrinsics"] == b["intrinsics"]).all()
    c = WhuDataset(tiny_whu, opts)
    c.set_epoch(1)
    assert not (c[0]["images"] == a["images"]).all()
