"""densify: conventions, geometric filter, normals, resume, devices, on analytic scenes.

The network is replaced by an *oracle* with the same interface that ray-casts the exact
depth for the intrinsics and pose it is given: whatever densify passes to the network and
writes must then agree with the scene when read back the way COLMAP reads it.
"""
import json

import numpy as np
import pytest
import torch

from sdlmvs_colmap.densify import (DensifyOptions, densify, find_dense_workspace, geometric_filter,
                                   network_size, normals_from_depth, resolve_device)
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import backproject
from sdlmvs_colmap.io.colmap_bin import read_array
from sdlmvs_colmap.sfm import reconstruction_from_poses

SLOPE = (0.3, 0.1)  # tilted ground z = a x + b y: a half-pixel slip shows up as a height error


def plane_height(x, y):
    return SLOPE[0] * x + SLOPE[1] * y


def plane_raycast(K, T, w, h):
    """Exact z-depth (h, w) of the tilted plane, pixel-centre K."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world ray per unit camera z
    n = np.array([-SLOPE[0], -SLOPE[1], 1.0])
    s = -(n @ C) / (d @ n)
    return np.where(s > 0, s, 0).astype(np.float32)


def nadir_pose(cx, cy, alt):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = -T[:3, :3] @ np.array([cx, cy, alt])
    return T


class OracleModel(torch.nn.Module):
    """Stands in for SDL-MVS: exact depth of ``depth_fn`` for the reference it is given."""

    stride = 16

    def __init__(self, depth_fn, sigma=0.05):
        super().__init__()
        self.depth_fn = depth_fn
        self.sigma = sigma
        self.calls = []
        self.ranges = []  # (depth_min, depth_max, true depth) per call

    def forward(self, images, intrinsics, cam_from_world, depth_min, depth_max, volume_mb=None):
        B, N, _, H, W = images.shape
        self.calls.append((N, H, W, float(depth_min[0].min()), float(depth_max[0].max())))
        K = intrinsics[0, 0].double().numpy()
        T = cam_from_world[0, 0].double().numpy()
        depth = torch.from_numpy(self.depth_fn(K, T, W, H))[None].float()
        self.ranges.append((depth_min, depth_max, depth))
        return {"depth": depth, "confidence": torch.full_like(depth, 0.9),
                "sigma": torch.full_like(depth, self.sigma), "stages": []}


def build_workspace(root, depth_fn, colour_fn, centres, alt=60.0, width=160, height=120, focal=120.0,
                    n_points=400, seed=0):
    """A COLMAP dense workspace root/dense (PINHOLE model with sparse points, textured images)."""
    import cv2

    rng = np.random.default_rng(seed)
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    cams, pts = [], []
    (root / "dense" / "images").mkdir(parents=True)
    for i, (cx, cy) in enumerate(centres):
        T = nadir_pose(cx, cy, alt)
        cams.append({"name": f"img_{i:02d}.png", "K": K, "cam_from_world": T, "width": width, "height": height})
        depth = depth_fn(K, T, width, height)
        P = backproject(depth, K, T)
        cv2.imwrite(str(root / "dense" / "images" / cams[-1]["name"]), colour_fn(P)[..., ::-1])
        flat = P[depth > 0]
        pts.append(flat[rng.choice(len(flat), n_points // len(centres), replace=False)])
    rec = reconstruction_from_poses(cams, np.concatenate(pts))
    (root / "dense" / "sparse").mkdir(parents=True)
    rec.write(root / "dense" / "sparse")
    return root, cams


def checker(P):
    c = ((np.floor(P[..., 0] / 2) + np.floor(P[..., 1] / 2)) % 2)
    rgb = np.stack([60 + 120 * c, 140 + 60 * c, 60 + 0 * c], -1)
    return np.nan_to_num(rgb).astype(np.uint8)


GRID = [(x, y) for y in (-8.0, 8.0) for x in (-12.0, 0.0, 12.0)]


@pytest.fixture
def plane_ws(tmp_path):
    return build_workspace(tmp_path, plane_raycast, checker, GRID)


def colmap_backproject(depth, cam):
    """World points of a depth map exactly as COLMAP's fusion computes them: corner-origin K
    scaled by (map size / image size), pixel (c, r) sampled at (c + 0.5, r + 0.5)."""
    h, w = depth.shape
    Kc = np.array(cam["K"], dtype=np.float64)
    Kc[0, 2] += 0.5
    Kc[1, 2] += 0.5
    sx, sy = w / cam["width"], h / cam["height"]
    fx, fy, cx, cy = Kc[0, 0] * sx, Kc[1, 1] * sy, Kc[0, 2] * sx, Kc[1, 2] * sy
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    X = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], -1)
    T = cam["cam_from_world"]
    return (X - T[:3, 3]) @ T[:3, :3]


def test_depth_maps_agree_with_the_scene_in_colmap_convention(plane_ws):
    root, cams = plane_ws
    model = OracleModel(plane_raycast)
    # refine=None: the network's depth as it is (the refinement has tests of its own, test_refine.py)
    res = densify(root, DensifyOptions(views=3, max_size=96, device="cpu", refine=None), model=model)
    assert sorted(res.computed) == [c["name"] for c in cams]
    # 160x120 with long side <= 96 and stride 16: 96 x 64 (anisotropic: 0.6 x 0.533)
    assert set(res.input_size.values()) == {(96, 64)}
    assert all(call[:3] == (3, 64, 96) for call in model.calls)
    stereo = root / "dense" / "stereo"
    for cam in cams:
        for kind in ("photometric", "geometric"):
            depth = read_array(stereo / "depth_maps" / f"{cam['name']}.{kind}.bin")
            assert depth.shape == (64, 96)
            P = colmap_backproject(depth, cam)[depth > 0]
            assert len(P) > 0.5 * depth.size
            np.testing.assert_allclose(P[:, 2], plane_height(P[:, 0], P[:, 1]), atol=2e-3)
        n = read_array(stereo / "normal_maps" / f"{cam['name']}.geometric.bin")
        n_world = n[depth > 0] @ cam["cam_from_world"][:3, :3]  # camera -> world rotation
        true_n = np.array([-SLOPE[0], -SLOPE[1], 1.0]) / np.linalg.norm([-SLOPE[0], -SLOPE[1], 1.0])
        assert np.median(n_world @ true_n) > 0.999
        assert read_array(stereo / "confidence_maps" / f"{cam['name']}.bin").shape == (64, 96)
        assert read_array(stereo / "sigma_maps" / f"{cam['name']}.bin").shape == (64, 96)
    pm = (stereo / "patch-match.cfg").read_text().splitlines()
    assert pm[0] == cams[0]["name"] and len(pm[1].split(", ")) == 2
    assert (stereo / "fusion.cfg").read_text().split() == [c["name"] for c in cams]
    # the depth range handed to the network brackets the true depths (about 45-70 m), per pixel
    assert all(lo < 45 and hi > 72 for *_, lo, hi in model.calls)
    for lo, hi, true in model.ranges:
        assert lo.shape == hi.shape == (1, 64, 96)
        assert ((lo <= true) & (true <= hi)).all()
    slab = json.loads((stereo / "densify.json").read_text())["images"][cams[0]["name"]]["slab"]
    n = np.array([-SLOPE[0], -SLOPE[1], 1.0]) / np.linalg.norm([-SLOPE[0], -SLOPE[1], 1.0])
    assert np.dot(slab[:3], n) > 0.9999  # the tie points' plane is the ground's


def test_scene_slab_narrows_each_pixels_range(plane_ws):
    """On the sloping ground the slab's per-pixel ranges are several times narrower than the
    image's one range; --no-slab (ViewOptions(slab=False)) hands the network that one range."""
    from sdlmvs_colmap.views import ViewOptions

    root, cams = plane_ws
    slab = OracleModel(plane_raycast)
    densify(root, DensifyOptions(views=3, max_size=96, device="cpu"), model=slab)
    flat = OracleModel(plane_raycast)
    res = densify(root, DensifyOptions(views=3, max_size=96, device="cpu",
                                       view_options=ViewOptions(slab=False)), model=flat)
    assert len(res.computed) == len(cams)  # a different setting: recomputed, not reused
    for (lo, hi, _), (flo, fhi, _) in zip(slab.ranges, flat.ranges):
        assert flo.shape == (1,) and fhi.shape == (1,)
        assert float((hi - lo).mean()) < 0.5 * float(fhi - flo)


def test_rerun_skips_finished_images_and_force_redoes(plane_ws):
    root, cams = plane_ws
    opts = DensifyOptions(views=3, max_size=64, device="cpu")
    densify(root, opts, model=OracleModel(plane_raycast))
    target = root / "dense" / "stereo" / "depth_maps" / f"{cams[0]['name']}.geometric.bin"
    before = target.stat().st_mtime_ns
    again = OracleModel(plane_raycast)
    res = densify(root / "dense", opts, model=again)  # WS/dense itself is accepted too
    assert res.computed == [] and len(res.reused) == len(cams) and again.calls == []
    assert target.stat().st_mtime_ns == before
    forced = OracleModel(plane_raycast)
    res = densify(root, DensifyOptions(views=3, max_size=64, device="cpu", force=True), model=forced)
    assert len(res.computed) == len(cams) and len(forced.calls) == len(cams)
    # other settings: nothing stale is kept
    resized = OracleModel(plane_raycast)
    res = densify(root, DensifyOptions(views=3, max_size=96, device="cpu"), model=resized)
    assert len(res.computed) == len(cams) and read_array(target).shape == (64, 96)
    # new filter thresholds: the network is not rerun, every geometric mask is redone
    before = target.stat().st_mtime_ns
    strict = OracleModel(plane_raycast)
    res = densify(root, DensifyOptions(views=3, max_size=96, device="cpu", max_rel_depth=0.005), model=strict)
    assert res.computed == [] and strict.calls == [] and target.stat().st_mtime_ns != before


def test_zncc_prior_is_a_densify_setting(plane_ws):
    root, cams = plane_ws
    stereo = root / "dense" / "stereo"
    target = stereo / "depth_maps" / f"{cams[0]['name']}.photometric.bin"
    densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, refine=None))
    plain = read_array(target)
    res = densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, refine=None, zncc_weight=10))
    assert len(res.computed) == len(cams)  # maps made without the prior are not reused
    assert json.loads((stereo / "densify.json").read_text())["zncc_weight"] == 10
    assert not np.allclose(read_array(target), plain)
    with pytest.raises(SdlmvsError, match="zncc_weight"):
        densify(root, DensifyOptions(views=3, max_size=64, device="cpu", zncc_weight=5), model=OracleModel(plane_raycast))
    from sdlmvs_colmap.model import load_model
    mine = load_model(None)
    densify(root, DensifyOptions(views=3, max_size=64, device="cpu", refine=None, zncc_weight=5, force=True), model=mine)
    assert mine.config.zncc_weight == 0  # a caller's network is not changed
    with pytest.raises(SdlmvsError, match="zncc_weight must be"):
        densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, zncc_weight=-1))


@pytest.mark.parametrize("option,value,recorded,bad", [("test_passes", 2, 2, 0),
                                                       ("test_scales", (1.0, 2.0), [1.0, 2.0], (8.0,))])
def test_test_time_passes_are_a_densify_setting(plane_ws, option, value, recorded, bad):
    root, cams = plane_ws
    stereo = root / "dense" / "stereo"
    target = stereo / "sigma_maps" / f"{cams[0]['name']}.bin"
    densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, refine=None, force=True))
    plain = read_array(target)
    res = densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, refine=None, **{option: value}))
    assert len(res.computed) == len(cams)  # maps of one pass are not reused
    assert json.loads((stereo / "densify.json").read_text())[option] == recorded
    assert (read_array(target) <= plain).all() and not np.array_equal(read_array(target), plain)
    from sdlmvs_colmap.model import load_model
    mine = load_model(None)
    before = getattr(mine.config, option)
    densify(root, DensifyOptions(views=3, max_size=64, device="cpu", refine=None, force=True, **{option: value}), model=mine)
    assert getattr(mine.config, option) == before  # a caller's network is not changed
    with pytest.raises(SdlmvsError, match=f"{option} must be"):
        densify(root, DensifyOptions(views=3, max_size=64, device="cpu", weights=None, **{option: bad}))


def test_geometric_filter_drops_inconsistent_pixels():
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    Ts = [nadir_pose(x, 0.0, 50.0) for x in (0.0, 5.0, -5.0)]
    depths = [plane_raycast(K, T, 64, 48) for T in Ts]
    ref = depths[0].copy()
    ref[10:20, 10:20] *= 1.05  # a wrong patch: 5% too far
    srcs = [(d, K, T) for d, T in zip(depths[1:], Ts[1:])]
    mask = geometric_filter(ref, K, Ts[0], srcs, min_consistent=2, max_reproj_px=1.0, max_rel_depth=0.01)
    assert not mask[10:20, 10:20].any()
    assert mask[30:40, 25:40].all()


def test_geometric_filter_with_seeing_asks_only_the_sources_that_see_a_pixel():
    # Sources 20 m left and right of a 32 m wide footprint: each sees one side of the reference.
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    Ts = [nadir_pose(x, 0.0, 50.0) for x in (0.0, 20.0, -20.0)]
    depths = [plane_raycast(K, T, 64, 48) for T in Ts]
    ref = depths[0].copy()
    ref[10:20, 10:20] *= 1.05  # a wrong patch on the left side: 5 % too far
    srcs = [(d, K, T) for d, T in zip(depths[1:], Ts[1:])]
    plain = geometric_filter(ref, K, Ts[0], srcs, min_consistent=2, max_reproj_px=1.0, max_rel_depth=0.01)
    seeing = geometric_filter(ref, K, Ts[0], srcs, 2, 1.0, 0.01, seeing=True)
    assert not plain.any()  # no pixel is in both sources
    assert seeing[:, :20].sum() > 0.5 * 48 * 20 and seeing[:, 48:].all()  # one source sees each side
    assert not seeing[10:20, 10:20].any()  # the one that sees the wrong patch disagrees
    assert not seeing[:, 30:34].any()  # no source sees the middle: never kept on no evidence


def test_normals_from_depth_of_a_tilted_plane_face_the_camera():
    K = np.array([[80.0, 0, 39.5], [0, 80.0, 29.5], [0, 0, 1]])
    T = nadir_pose(0.0, 0.0, 40.0)
    depth = plane_raycast(K, T, 80, 60)
    depth[:5] = 0  # a hole: no normal there, and its border still gets a unit normal
    n = normals_from_depth(depth, K)
    assert np.all(n[:5] == 0)
    valid = depth > 0
    np.testing.assert_allclose(np.linalg.norm(n[valid], axis=-1), 1.0, atol=1e-5)
    assert np.all(n[valid][:, 2] < 0)  # towards the camera
    true_cam = T[:3, :3] @ (np.array([-SLOPE[0], -SLOPE[1], 1.0]) / np.linalg.norm([-SLOPE[0], -SLOPE[1], 1.0]))
    assert np.median(n[8:] @ true_cam) > 0.9999


def test_network_size_bounds_memory_for_a_20mp_photo():
    assert network_size(5472, 3648, 1600, 16) == (1600, 1056)
    assert network_size(1600, 1200, 1600, 16) == (1600, 1200)
    assert network_size(100, 40, 1600, 16) == (96, 32)


def test_device_and_workspace_errors(tmp_path):
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(SdlmvsError, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(SdlmvsError, match="unknown device"):
        resolve_device("tpu")
    with pytest.raises(SdlmvsError, match="does not exist"):
        find_dense_workspace(tmp_path / "nope")
    with pytest.raises(SdlmvsError, match="no COLMAP dense workspace"):
        find_dense_workspace(tmp_path)


def test_distorted_workspace_is_refused(tmp_path):
    import pycolmap

    root, cams = build_workspace(tmp_path, plane_raycast, checker, GRID[:3])
    rec = pycolmap.Reconstruction(root / "dense" / "sparse")
    for cam in rec.cameras.values():
        cam.model = "SIMPLE_RADIAL"
        cam.params = [120.0, 80.0, 60.0, 0.01]
    rec.write(root / "dense" / "sparse")
    with pytest.raises(SdlmvsError, match="not PINHOLE"):
        densify(root, DensifyOptions(views=3, device="cpu"), model=OracleModel(plane_raycast))


def test_cli_reports_user_errors_in_one_line(tmp_path, capsys):
    from sdlmvs_colmap.cli import main

    assert main(["densify", str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.strip() == f"sdlmvs: error: workspace does not exist: {tmp_path / 'nope'}"
    assert main(["undistort", str(tmp_path)]) == 2
    assert "no sparse model" in capsys.readouterr().err
    if not torch.cuda.is_available():
        root, _ = build_workspace(tmp_path / "w", plane_raycast, checker, GRID[:3])
        assert main(["densify", str(root), "--device", "cuda", "--views", "3"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err


def test_sources_from_the_opposite_flight_line_are_turned_to_the_reference_heading():
    """infer_depth turns a source whose x axis opposes the reference's by 180 degrees, with a
    camera that still sees every world point where the turned image shows it."""
    from sdlmvs_colmap.densify import infer_depth
    from sdlmvs_colmap.geometry import project, rotate_180

    rng = np.random.default_rng(0)
    W, H = 64, 48
    K = np.array([[50.0, 0, 30.2], [0, 50.0, 22.7], [0, 0, 1]])
    nadir = np.diag([1.0, -1.0, -1.0, 1.0])
    nadir[:3, 3] = [0, 0, 40]
    opposite = np.diag([-1.0, 1.0, -1.0, 1.0])  # same nadir view, heading turned by 180 degrees
    opposite[:3, 3] = [-5, 0, 40]
    rgbs = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(3)]
    seen = {}

    class Spy(torch.nn.Module):
        def forward(self, images, intrinsics, cam_from_world, dmin, dmax, volume_mb=None):
            seen.update(images=images, K=intrinsics, T=cam_from_world)
            z = torch.full((1, H, W), 40.0)
            return {"depth": z, "confidence": z * 0, "sigma": z * 0}

    infer_depth(Spy(), "cpu", rgbs, [K, K, K], [nadir, nadir, opposite], (W, H), (30.0, 50.0))
    got = (seen["images"][0].permute(0, 2, 3, 1) * 255).round().byte().numpy()
    assert (got[1] == rgbs[1]).all()                       # same heading: untouched
    assert (got[2] == rgbs[2][::-1, ::-1]).all()           # opposite heading: turned
    K2, T2 = seen["K"][0, 2].double().numpy(), seen["T"][0, 2].double().numpy()
    assert float(T2[0, :3] @ nadir[0, :3]) > 0              # now faces the reference's way
    pts = rng.uniform([-10, -10, 0], [10, 10, 5], (50, 3))
    u, v, _ = project(pts, K, opposite)
    u2, v2, _ = project(pts, K2, T2)
    assert np.allclose(u2, W - 1 - u, atol=1e-4) and np.allclose(v2, H - 1 - v, atol=1e-4)
    assert np.allclose(rotate_180(*rotate_180(K, opposite, W, H), W, H)[1], opposite)
