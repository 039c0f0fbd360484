"""The torch dataset keeps WHU cameras consistent: GT depth of the reference, back-projected
with the dataset's K / cam_from_world and projected into a source, lands on that source's
surface (checked against the source's own GT depth), also after random crops and resizes.
The flight-like augmentations (view count, COLMAP-style range) stay inside their bounds."""
import numpy as np
import pytest

from sdlmvs_colmap.geometry import backproject, project
from sdlmvs_colmap.io import whu
from sdlmvs_colmap.model.data import DataOptions, WhuDataset, colmap_like_range


@pytest.mark.parametrize("crop,scale", [(None, None), ((128, 64), None), ((128, 64), (0.6, 0.9))])
def test_cameras_reproject_ground_truth(tiny_whu, crop, scale):
    ds = WhuDataset(tiny_whu, DataOptions(views=3, crop=crop, random_crop=crop is not None, jitter=True, seed=5,
                                          scale_range=scale))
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
    if scale is None:
        shift_u, shift_v = np.median(u - uc), np.median(v - vc)
        assert shift_u == pytest.approx(round(shift_u), abs=1e-3)
        assert shift_v == pytest.approx(round(shift_v), abs=1e-3)
    else:  # pixel centres scale about the image corner: u' = (u + 0.5) s - 0.5 - crop offset
        s = K[1][0, 0] / src_cam.K[0, 0]
        assert 0.6 - 1e-3 <= s <= 0.9 + 1e-3
        off = (u + 0.5) * s - 0.5 - uc
        assert np.ptp(off) < 1e-3 and off[0] == pytest.approx(round(off[0]), abs=1e-3)
    assert np.allclose(T[1], src_cam.cam_from_world, atol=1e-4)


def test_resize_keeps_the_pixel_centre_convention(tiny_whu):
    """A 0.5x resize maps source pixel centre u to (u + 0.5) / 2 - 0.5, in K and in the image."""
    full = WhuDataset(tiny_whu, DataOptions(views=3))[0]
    half = WhuDataset(tiny_whu, DataOptions(views=3, scale_range=(0.5, 0.5)))[0]
    assert half["images"].shape[-2:] == (64, 128) and half["depth"].shape == (64, 128)
    K, Kh = full["intrinsics"][0].double(), half["intrinsics"][0].double()
    assert float(Kh[0, 0]) == pytest.approx(float(K[0, 0]) / 2)
    assert float(Kh[0, 2]) == pytest.approx((float(K[0, 2]) + 0.5) / 2 - 0.5)
    # nearest-exact depth: half-res pixel (i, j) holds full-res pixel (2i + 1, 2j + 1)
    assert (half["depth"] == full["depth"][1::2, 1::2]).all()


def test_view_count_and_colmap_range_augmentations(tiny_whu):
    opts = DataOptions(views=5, min_views=3, colmap_range_prob=1.0, seed=3)
    ds = WhuDataset(tiny_whu, opts)
    counts = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            item = ds[i]
            n = item["images"].shape[0]
            counts.add(n)
            assert item["intrinsics"].shape[0] == n == item["cam_from_world"].shape[0]
            z = item["depth"][item["depth"] > 0].double().numpy()
            p1, p99 = np.percentile(z, (1, 99))
            lo, hi = float(item["depth_min"]), float(item["depth_max"])
            assert 0.75 * p1 - 1e-3 <= lo <= p1 + 1e-3 and p99 - 1e-3 <= hi <= 1.25 * p99 + 1e-3
    assert counts == {3, 4, 5}
    assert colmap_like_range(np.zeros((8, 8), np.float32), np.random.default_rng(0), (0.75, 1.25),
                             (1.0, 2.0)) == (1.0, 2.0)


def test_jitter_and_crops_are_deterministic(tiny_whu):
    opts = DataOptions(views=3, crop=(128, 64), random_crop=True, jitter=True, seed=1)
    a, b = WhuDataset(tiny_whu, opts)[0], WhuDataset(tiny_whu, opts)[0]
    assert (a["images"] == b["images"]).all() and (a["intrinsics"] == b["intrinsics"]).all()
    c = WhuDataset(tiny_whu, opts)
    c.set_epoch(1)
    assert not (c[0]["images"] == a["images"]).all()


def test_randomize_is_deterministic_per_view_and_leaves_geometry(tiny_whu):
    base = DataOptions(views=5, crop=(128, 64), random_crop=True, jitter=True, seed=1)
    rand = DataOptions(**{**base.__dict__, "randomize": 1.0})
    plain, a, b = WhuDataset(tiny_whu, base)[0], WhuDataset(tiny_whu, rand)[0], WhuDataset(tiny_whu, rand)[0]
    assert (a["images"] == b["images"]).all()
    for key in ("intrinsics", "cam_from_world", "depth", "depth_min", "depth_max"):
        assert (a[key] == plain[key]).all()  # crops, scale and range draws are unchanged
    img = a["images"].numpy()
    assert img.dtype == np.float32 and img.min() >= 0 and img.max() <= 1
    change = np.abs(img - plain["images"].numpy()).mean(axis=(1, 2, 3))
    assert (change > 0.005).all()  # every view is altered with p = 1 ...
    assert len(np.unique(np.round(change, 4))) == len(change)  # ... and each differently


def test_randomize_effects_stay_in_range():
    from sdlmvs_colmap.model.augment import randomize_views

    rng = np.random.default_rng(0)
    stack = rng.random((3, 64, 96, 3), dtype=np.float32)
    assert randomize_views(stack, rng, 0.0) is stack
    for p in (0.3, 1.0):
        out = randomize_views(stack, np.random.default_rng(1), p)
        assert out.shape == stack.shape and out.dtype == np.float32
        assert np.isfinite(out).all() and out.min() >= 0 and out.max() <= 1


def test_world_texture_is_a_function_of_the_world_point():
    from sdlmvs_colmap.model.augment import world_texture

    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (40, 30, 3)) + [4e5, 5.6e6, 30.0]  # projected coordinates
    pts[:3] = np.nan
    other = pts[::-1, ::-1]  # a second "view" of the same points, in another pixel order
    factor = world_texture(np.stack([pts, other]), np.random.default_rng(7))
    assert factor.shape == (2, 40, 30, 3) and factor.dtype == np.float32
    assert np.allclose(factor[1], factor[0][::-1, ::-1], atol=1e-5)  # one albedo per point
    assert (factor[0][:3] == 1).all()  # no surface, no change
    inside = factor[0][3:]
    assert inside.min() >= 1 - 0.6 * 1.4 - 1e-6 and inside.max() <= 1 + 0.6 * 1.4 + 1e-6
    assert inside.std() > 0.02  # a texture, not a constant
    again = world_texture(np.stack([pts, other]), np.random.default_rng(7))
    assert (again == factor).all()


def _photo(h: int = 96, w: int = 128) -> np.ndarray:
    """A colourful test "photo": stripes, a gradient and a red square, float32 RGB in [0, 1]."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([0.5 + 0.4 * np.sin(xx / 3), yy / h, 0.5 + 0.4 * np.cos((xx + yy) / 5)], -1)
    img[10:30, 10:30] = (1.0, 0.0, 0.0)
    return img.astype(np.float32)


def test_photo_texture_is_a_function_of_the_world_point():
    from sdlmvs_colmap.model.augment import photo_texture

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:40, 0:30].astype(np.float64) * 0.1  # 0.1 m apart, as a view's neighbours
    pts = np.stack([xx, yy, rng.uniform(0, 10, xx.shape)], -1) + [4e5, 5.6e6, 30.0]
    pts[:3] = np.nan
    other = pts[::-1, ::-1]
    photos = (_photo(), _photo(64, 64)[..., ::-1].copy())
    factor = photo_texture(np.stack([pts, other]), np.random.default_rng(7), photos)
    assert factor.shape == (2, 40, 30, 3) and factor.dtype == np.float32
    assert np.allclose(factor[1], factor[0][::-1, ::-1], atol=1e-5)  # one albedo per point
    assert (factor[0][:3] == 1).all()  # no surface, no change
    inside = factor[0][3:]
    assert inside.min() >= 0.2 and inside.max() <= 2.5 and inside.std() > 0.02
    assert (photo_texture(np.stack([pts, other]), np.random.default_rng(7), photos) == factor).all()
    # finer than the views' sampling, the photo is blurred first: a 0.1 m-GSD view of a photo at
    # 0.001 m a pixel sees its mean colour, not aliased stripes
    fine = photo_texture(pts[None], np.random.default_rng(7), photos, scale_m=(0.001, 0.001))
    assert fine[0][3:].std() < 0.5 * inside.std()


def test_texture_photos_load_as_rgb_and_bad_folders_fail(tmp_path):
    import cv2

    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.model.augment import load_texture_photos

    img = np.zeros((600, 2400, 3), np.uint8)
    img[:, :, 2] = 255  # BGR: red
    cv2.imwrite(str(tmp_path / "b_red.png"), img)
    cv2.imwrite(str(tmp_path / "a_grey.jpg"), np.full((100, 80), 128, np.uint8))
    (tmp_path / "notes.txt").write_text("not a photo")
    grey, red = load_texture_photos(tmp_path, max_side=1200)
    assert red.shape == (300, 1200, 3) and red.dtype == np.float32
    assert np.allclose(red[..., 0], 1.0) and np.allclose(red[..., 1:], 0.0)
    assert grey.shape == (100, 80, 3) and np.allclose(grey, 128 / 255, atol=0.01)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SdlmvsError, match="no readable"):
        load_texture_photos(empty)


def test_photo_retexture_changes_the_images_deterministically(tiny_whu):
    base = DataOptions(views=3, crop=(128, 64), random_crop=True, seed=1, retexture=1.0)
    photo = DataOptions(**{**base.__dict__, "texture_photos": (_photo(),)})
    procedural, a, b = WhuDataset(tiny_whu, base)[0], WhuDataset(tiny_whu, photo)[0], WhuDataset(tiny_whu, photo)[0]
    assert (a["images"] == b["images"]).all()
    assert (a["depth"] == procedural["depth"]).all()
    assert np.abs(a["images"].numpy() - procedural["images"].numpy()).mean() > 0.005


def test_retexture_changes_only_the_images_and_is_deterministic(tiny_whu):
    base = DataOptions(views=3, crop=(128, 64), random_crop=True, jitter=True, seed=1, scale_range=(0.5, 1.0))
    tex = DataOptions(**{**base.__dict__, "retexture": 1.0})
    plain, a, b = WhuDataset(tiny_whu, base)[0], WhuDataset(tiny_whu, tex)[0], WhuDataset(tiny_whu, tex)[0]
    assert (a["images"] == b["images"]).all()
    for key in ("intrinsics", "cam_from_world", "depth", "depth_min", "depth_max"):
        assert (a[key] == plain[key]).all()
    img = a["images"].numpy()
    assert img.min() >= 0 and img.max() <= 1
    assert (np.abs(img - plain["images"].numpy()).mean(axis=(1, 2, 3)) > 0.005).all()
    off = DataOptions(**{**base.__dict__, "retexture": 0.0})
    assert (WhuDataset(tiny_whu, off)[0]["images"] == plain["images"]).all()


def test_retexture_places_each_view_through_its_own_cropped_depth(tiny_whu, monkeypatch):
    """The source views' depth maps follow their resize and crop windows: a reference pixel's
    world point, projected into a source, meets the same point in that source's depth."""
    import sdlmvs_colmap.model.data as data
    from sdlmvs_colmap.geometry import project

    seen = {}
    real = data.retexture_views

    def spy(stack, points, rng, *args):
        seen["points"] = points
        return real(stack, points, rng, *args)

    monkeypatch.setattr(data, "retexture_views", spy)
    for seed, scale in ((0, (0.5, 1.0)), (1, None), (2, (0.5, 1.0))):
        opts = DataOptions(views=5, crop=(128, 64), random_crop=True, seed=seed, scale_range=scale, retexture=1.0)
        item = WhuDataset(tiny_whu, opts)[0]
        points = seen["points"]
        K = item["intrinsics"].numpy().astype(np.float64)
        T = item["cam_from_world"].numpy().astype(np.float64)
        X = points[0].reshape(-1, 3)
        X = X[np.isfinite(X[:, 0])]
        compared = 0
        for v in range(1, len(points)):
            u, w, z = project(X, K[v], T[v])
            ui, wi = np.rint(u).astype(int), np.rint(w).astype(int)
            inside = (ui >= 0) & (ui < 128) & (wi >= 0) & (wi < 64) & (z > 0)
            if inside.sum() < 300:
                continue
            compared += 1
            gap = np.linalg.norm(points[v][wi[inside], ui[inside]] - X[inside], axis=1)
            # about a pixel's footprint; a source depth cropped at the reference's window puts
            # roofs on the ground, metres off
            assert np.nanpercentile(gap, 90) < 0.25
        assert compared >= 2


def test_decoded_cache_returns_the_same_items(tiny_whu):
    opts = DataOptions(views=3, crop=(128, 64), random_crop=True, jitter=True, seed=2)
    cached = WhuDataset(tiny_whu, DataOptions(**{**opts.__dict__, "cache_mb": 100.0}))
    plain = WhuDataset(tiny_whu, opts)
    for _ in range(2):  # the second pass reads from the cache
        for i in range(len(plain)):
            assert (cached[i]["images"] == plain[i]["images"]).all()
            assert (cached[i]["depth"] == plain[i]["depth"]).all()
    assert cached._cache and not plain._cache


def test_slab_ranges_hold_the_true_depth_per_pixel_and_narrow_it(tiny_whu):
    """``slab_range_prob``: per-pixel (H, W) ranges that contain the reference's true depths
    (bar the percentile tails) and are narrower than the COLMAP-like range they cut; items
    without a slab carry constant maps, so a batch can mix both."""
    import torch

    common = dict(views=3, crop=(128, 64), random_crop=True, scale_range=(0.6, 1.0), colmap_range_prob=1.0, seed=2)
    ds = WhuDataset(tiny_whu, DataOptions(slab_range_prob=0.5, **common))
    plain = WhuDataset(tiny_whu, DataOptions(**common))
    kinds = set()
    for i in range(len(ds)):
        item, ref = ds[i], plain[i]
        lo, hi, gt = item["depth_min"].numpy(), item["depth_max"].numpy(), item["depth"].numpy()
        assert lo.shape == hi.shape == gt.shape and (hi > lo).all()
        assert torch.equal(item["depth"], ref["depth"])  # the slab draws change nothing else
        assert (lo >= float(ref["depth_min"]) - 1e-3).all() and (hi <= float(ref["depth_max"]) + 1e-3).all()
        if np.ptp(lo) == 0 and np.ptp(hi) == 0:
            kinds.add("constant")
            continue
        kinds.add("slab")
        m = gt > 0
        inside = (gt[m] >= lo[m]) & (gt[m] <= hi[m])
        assert inside.mean() > 0.97
        assert (hi - lo).mean() < 0.8 * (float(ref["depth_max"]) - float(ref["depth_min"]))
    assert kinds == {"constant", "slab"}
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["depth_min"].shape == (2, 64, 128)


def test_slab_like_needs_depth():
    from sdlmvs_colmap.model.data import slab_like

    assert slab_like(np.zeros((8, 8), np.float32), np.eye(3), np.eye(4), np.random.default_rng(0),
                     (0.1, 0.4), 2.0) is None
