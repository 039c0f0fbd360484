"""adapt: self-supervised fine-tuning on a tiny analytic dense workspace (box on a checker plane)."""
import json
from dataclasses import replace as dataclasses_replace

import numpy as np
import pytest
import torch

from _dense_fixture import nadir_pose, raycast, texture
from sdlmvs_colmap.adapt import AdaptOptions, adapt, adapt_precision, consistency_loss, photometric_loss
from sdlmvs_colmap.cli import main
from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import backproject
from sdlmvs_colmap.model.warping import ref_to_src
from sdlmvs_colmap.sfm import reconstruction_from_poses

W, H, FOCAL = 320, 240, 240.0
CENTRES = [(x, y) for y in (-6.0, 6.0) for x in (-8.0, 0.0, 8.0)]


def write_scene(root, centres=CENTRES, seed=0):
    """root/dense: PINHOLE model with sparse points on the surface, textured images."""
    import cv2

    rng = np.random.default_rng(seed)
    K = np.array([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]])
    (root / "dense" / "images").mkdir(parents=True)
    cams, pts = [], []
    for i, (cx, cy) in enumerate(centres):
        T = nadir_pose(cx, cy)
        cams.append({"name": f"img_{i:02d}.png", "K": K, "cam_from_world": T, "width": W, "height": H})
        depth, P, _ = raycast(K, T, W, H)
        cv2.imwrite(str(root / "dense" / "images" / cams[-1]["name"]), texture(P)[..., ::-1])
        flat = backproject(depth, K, T)[depth > 0]
        pts.append(flat[rng.choice(len(flat), 80, replace=False)])
    (root / "dense" / "sparse").mkdir()
    reconstruction_from_poses(cams, np.concatenate(pts)).write(root / "dense" / "sparse")
    return root, cams


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("adapt_ws"))


def test_photometric_and_consistency_losses_vanish_at_the_true_depth(scene):
    root, cams = scene
    import cv2

    imgs, Ks, Ts, depths = [], [], [], []
    for c in cams[:2]:
        d, _, _ = raycast(c["K"], c["cam_from_world"], W, H)
        imgs.append(cv2.imread(str(root / "dense" / "images" / c["name"]))[..., ::-1] / 255.0)
        Ks.append(c["K"]), Ts.append(c["cam_from_world"]), depths.append(d)
    images = torch.tensor(np.stack(imgs), dtype=torch.float32).permute(0, 3, 1, 2)[None]
    K, T = (torch.tensor(np.stack(a), dtype=torch.float32)[None] for a in (Ks, Ts))
    H01 = ref_to_src(K[:, 0], T[:, 0], K[:, 1], T[:, 1])
    true = torch.from_numpy(depths[0])[None]
    for kind in ("ssim_l1", "zncc"):
        good = photometric_loss(images, true, [H01], kind)
        bad = photometric_loss(images, true * 1.05, [H01], kind)
        assert float(good) < 0.5 * float(bad), kind
    d1 = torch.from_numpy(depths[1])[None]
    assert float(consistency_loss(true, d1, H01, 0.05)) < 1e-3
    assert float(consistency_loss(true * 1.05, d1, H01, 0.05)) > 0.02


def test_zncc_ignores_a_shadow_and_the_ratio_mask_drops_it(scene):
    """A shadow in the source (a third of its pixels at 40 % brightness plus an offset) costs
    SSIM + L1 at the true depth; ZNCC is blind to it inside the shadow, and the brightness
    ratio mask leaves the shadowed pixels out of SSIM + L1 (all but the shadow's edge band)."""
    root, cams = scene
    import cv2

    imgs, Ks, Ts = [], [], []
    for c in cams[:2]:
        imgs.append(cv2.imread(str(root / "dense" / "images" / c["name"]))[..., ::-1] / 255.0)
        Ks.append(c["K"]), Ts.append(c["cam_from_world"])
    true = torch.from_numpy(raycast(cams[0]["K"], cams[0]["cam_from_world"], W, H)[0])[None]
    images = torch.tensor(np.stack(imgs), dtype=torch.float32).permute(0, 3, 1, 2)[None]
    shadowed = images.clone()
    shadowed[0, 1, :, :, : W // 3] = 0.4 * shadowed[0, 1, :, :, : W // 3] + 0.05
    K, T = (torch.tensor(np.stack(a), dtype=torch.float32)[None] for a in (Ks, Ts))
    H01 = ref_to_src(K[:, 0], T[:, 0], K[:, 1], T[:, 1])
    lit, dark = (float(photometric_loss(im, true, [H01], "ssim_l1")) for im in (images, shadowed))
    assert dark > 2 * lit
    z_lit, z_dark = (float(photometric_loss(im, true, [H01], "zncc")) for im in (images, shadowed))
    assert z_dark < 1.5 * z_lit + 0.01
    masked = float(photometric_loss(shadowed, true, [H01], "ssim_l1", max_ratio=1.5))
    assert masked < 0.25 * dark
    assert float(photometric_loss(images, true, [H01], "ssim_l1", max_ratio=1.5)) < 1.2 * lit
    with pytest.raises(SdlmvsError):
        photometric_loss(images, true, [H01], "census")


@pytest.mark.parametrize("precision,photometric,max_ratio",
                         [("fp32", "ssim_l1", None), ("bf16", "ssim_l1", None), ("fp32", "zncc", 1.5)])
def test_adapt_lowers_its_loss_and_densify_uses_the_weights(scene, tmp_path, precision, photometric, max_ratio):
    root, _ = scene
    out = tmp_path / "w" / "adapted.pt"
    # the photometric and tie-point terms (the other params' densify left maps: not used here)
    opts = AdaptOptions(minutes=60.0, max_steps=8, crop=(128, 96), max_size=320, lr=1e-3, held_crops=2,
                        device="cpu", precision=precision, w_pseudo=0.0, photometric=photometric,
                        photometric_max_ratio=max_ratio)
    res = adapt(root, out, opts)
    assert res.steps == 8
    assert res.loss_end < res.loss_start
    record = json.loads((out.parent / "adapt.json").read_text())
    assert record["steps"] == 8 and record["held_loss"]["end"] == pytest.approx(res.loss_end)
    assert record["precision"] == precision
    assert record["train_loss"]["start"] is not None
    ds = densify(root, DensifyOptions(views=3, max_size=160, weights=str(out), device="cpu"))
    assert len(ds.computed) == len(CENTRES) and ds.mean_valid_photometric > 0.5
    info = json.loads((root / "dense" / "stereo" / "densify.json").read_text())
    assert info["weights"] == str(out)


def write_filtered_maps(root, cams, keep=0.5, seed=1):
    """Stored "geometric" maps: the true depth at a random ``keep`` of the pixels, 0 elsewhere
    (as densify's multi-view check leaves them)."""
    from sdlmvs_colmap.io.colmap_bin import write_array

    rng = np.random.default_rng(seed)
    maps = root / "dense" / "stereo" / "depth_maps"
    maps.mkdir(parents=True, exist_ok=True)
    for c in cams:
        d, _, _ = raycast(c["K"], c["cam_from_world"], W, H)
        write_array(maps / f"{c['name']}.geometric.bin", np.where(rng.random(d.shape) < keep, d, 0))


def test_pseudo_labels_are_the_filtered_depth_at_the_crop_pixels(tmp_path):
    """Each (u, v, z) the pseudo term supervises is the stored depth of the pixel the crop's
    reference sees there: resize, crop and K stay in step (checked by ray casting the crop)."""
    from sdlmvs_colmap.adapt import _Scene

    root, cams = write_scene(tmp_path)
    write_filtered_maps(root, cams)
    scene = _Scene(root / "dense", AdaptOptions(crop=(128, 96), max_size=W, pseudo_pixels=500,
                                                pseudo_max_step=None))
    assert len(scene.pseudo) == len(cams)
    rng = np.random.default_rng(0)
    for _ in range(3):
        for frames, _, _, pseudo in scene.draw(rng, 3):
            assert 0 < len(pseudo) <= 500
            truth, _, _ = raycast(frames[0].K, frames[0].T, 128, 96)
            u, v = pseudo[:, 0].astype(int), pseudo[:, 1].astype(int)
            np.testing.assert_allclose(pseudo[:, 2], truth[v, u], rtol=1e-5)
    # the crops drawn do not depend on the labels (the held crops compare runs)
    plain = _Scene(root / "dense", AdaptOptions(crop=(128, 96), max_size=W, w_pseudo=0.0))
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(3):
        for (fa, _, _, pa), (fb, _, _, pb) in zip(scene.draw(r1, 3), plain.draw(r2, 3)):
            assert len(pa) and not len(pb)
            np.testing.assert_array_equal(fa[0].K, fb[0].K)


def test_smooth_interior_drops_depth_edges_and_holes():
    from sdlmvs_colmap.adapt import smooth_interior

    d = np.full((6, 8), 100.0, np.float32)
    d[:, 5:] = 110.0  # a 10 % step between columns 4 and 5
    d[2, 2] = 0.0  # an unfiltered pixel
    keep = smooth_interior(d, 0.01)
    assert not keep[0].any() and not keep[-1].any() and not keep[:, 0].any()  # map border
    assert not keep[:, 4:6].any()  # both sides of the step
    assert not keep[1:4, 1:4].any()  # the hole and its neighbours
    assert keep[4, 2] and keep[3, 6]
    assert smooth_interior(d, 0.2)[:, 4:6][1:-1].all()  # a step below the threshold stays


def test_pseudo_labels_leave_out_depth_edges_and_uncertain_pixels(tmp_path):
    from sdlmvs_colmap.adapt import _Scene
    from sdlmvs_colmap.io.colmap_bin import write_array

    root, cams = write_scene(tmp_path)
    write_filtered_maps(root, cams, keep=1.0)
    name = cams[0]["name"]
    depth, _, _ = raycast(cams[0]["K"], cams[0]["cam_from_world"], W, H)
    sigma = np.full(depth.shape, 0.001, np.float32) * depth
    sigma[:, : W // 2] *= 10  # left half uncertain
    (root / "dense" / "stereo" / "sigma_maps").mkdir(parents=True)
    write_array(root / "dense" / "stereo" / "sigma_maps" / f"{name}.bin", sigma)
    scene = _Scene(root / "dense", AdaptOptions(max_size=W))
    labels = scene._labels(name)
    assert not labels[:, : W // 2].any()  # sigma above 0.3 % of the depth
    assert (labels[1:-1, W // 2 + 1:-1] > 0).mean() > 0.8  # mostly flat ground
    jump = np.abs(np.diff(depth, axis=1)) > 0.05 * depth[:, 1:]  # the box's walls and roof edge
    jump[:, : W // 2] = False
    rows, cols = np.nonzero(jump)
    assert len(rows) and not labels[rows, cols].any() and not labels[rows, cols + 1].any()
    assert (scene._labels(cams[1]["name"]) > 0).mean() > 0.8  # no sigma map: no sigma gate


def test_adapt_learns_from_the_filtered_maps(tmp_path):
    """With stored filtered maps the pseudo term is in the loss and training lowers it;
    ``w_pseudo=0`` leaves the maps unread."""
    root, cams = write_scene(tmp_path)
    write_filtered_maps(root, cams, keep=1.0)
    opts = AdaptOptions(minutes=60.0, max_steps=8, crop=(128, 96), max_size=320, lr=1e-3, held_crops=2,
                        device="cpu", precision="fp32", w_photometric=0.0, w_consistency=0.0, w_sparse=0.0)
    res = adapt(root, tmp_path / "w.pt", opts)
    assert json.loads((tmp_path / "adapt.json").read_text())["pseudo_maps"] == len(cams)
    assert res.terms_end["pseudo"] < res.terms_start["pseudo"]
    assert res.loss_start == pytest.approx(opts.w_pseudo * res.terms_start["pseudo"])
    off = adapt(root, tmp_path / "off" / "w.pt", dataclasses_replace(opts, w_pseudo=0.0, w_photometric=1.0))
    assert json.loads((tmp_path / "off" / "adapt.json").read_text())["pseudo_maps"] == 0
    assert off.terms_start["pseudo"] == 0


def test_adapt_is_deterministic(scene, tmp_path):
    root, _ = scene
    opts = AdaptOptions(minutes=60.0, max_steps=2, crop=(64, 48), max_size=320, held_crops=1, device="cpu")
    a = adapt(root, tmp_path / "a.pt", opts)
    b = adapt(root, tmp_path / "b" / "b.pt", opts)
    assert a.loss_end == b.loss_end


def test_adapt_precision():
    cpu = torch.device("cpu")
    assert adapt_precision("fp32", cpu) == "fp32" and adapt_precision("bf16", cpu) == "bf16"
    assert adapt_precision("auto", cpu) in ("fp32", "bf16")
    with pytest.raises(SdlmvsError, match="precision"):
        adapt_precision("fp16", cpu)


@pytest.mark.parametrize("change,match", [({"photometric": "census"}, "ssim_l1 or zncc"),
                                          ({"photometric_window": 4}, "odd"),
                                          ({"photometric_max_ratio": 0.9}, "above 1")])
def test_bad_photometric_options_are_errors(tmp_path, change, match):
    with pytest.raises(SdlmvsError, match=match):
        adapt(tmp_path, tmp_path / "w.pt", AdaptOptions(**change))


def test_cli_passes_the_loss_options(tmp_path, monkeypatch):
    import sdlmvs_colmap.adapt as adapt_module

    seen = {}
    monkeypatch.setattr(adapt_module, "adapt", lambda ws, out, opts: seen.update(ws=ws, out=out, opts=opts))
    assert main(["adapt", str(tmp_path), "-o", str(tmp_path / "w.pt"), "--photometric", "zncc",
                 "--photometric-max-ratio", "1.5", "--photometric-weight", "0.5", "--pseudo-weight", "3"]) == 0
    o = seen["opts"]
    assert (o.photometric, o.photometric_max_ratio, o.w_photometric, o.w_pseudo) == ("zncc", 1.5, 0.5, 3.0)
    assert seen["out"] == tmp_path / "w.pt"


def test_no_dense_workspace_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SdlmvsError, match="no COLMAP dense workspace"):
        adapt(tmp_path, tmp_path / "w.pt")
    assert main(["adapt", str(tmp_path / "missing"), "-o", str(tmp_path / "w.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sdlmvs: error:") and "\n" not in err
    assert not (tmp_path / "w.pt").exists()


def test_reconstruct_densifies_adapts_and_densifies_again(tmp_path, monkeypatch):
    """``reconstruct --adapt M``: densify with the given weights (adapt's filtered maps), adapt,
    then densify with the adapted weights; each a resumable stage."""
    from dataclasses import make_dataclass

    import cv2

    from sdlmvs_colmap import reconstruct as rc
    from sdlmvs_colmap.cli import build_parser

    images = tmp_path / "photos"
    images.mkdir()
    for i in range(3):
        cv2.imwrite(str(images / f"p{i}.jpg"), np.full((48, 64, 3), 100 + i, np.uint8))
    calls = []

    def fake_sfm(imgs, out, opts):
        calls.append("sfm")
        (out / "georef.json").write_text(json.dumps({"crs": "EPSG:32633", "offset": [0, 0, 0]}))
        return make_dataclass("Sfm", ["n_registered", "n_images"])(3, 3)

    def fake_adapt(ws, weights, opts):
        calls.append(("adapt", opts.minutes, opts.weights, weights))
        return make_dataclass("Adapted", ["steps"])(1)

    def fake_densify(ws, opts):
        calls.append(("densify", opts.weights))
        if opts.weights != "default":
            raise SdlmvsError("stop here")
        (ws / "dense" / "stereo").mkdir(parents=True, exist_ok=True)
        (ws / "dense" / "stereo" / "map.bin").write_text("default")
        return {}

    scored = []
    monkeypatch.setattr(rc, "tie_point_agreement",
                        lambda dense, held_out=None: scored.append(held_out) or {"within": 0.8, "tolerance": 0.003,
                                                                                  "held_out": held_out})
    monkeypatch.setattr(rc, "run_sfm", fake_sfm)
    monkeypatch.setattr(rc, "undistort", lambda out, opts: calls.append("undistort") or {})
    monkeypatch.setattr(rc, "adapt", fake_adapt)
    monkeypatch.setattr(rc, "densify", fake_densify)
    out = tmp_path / "out"
    with pytest.raises(SdlmvsError, match="stop here"):
        rc.reconstruct(images, out, rc.ReconstructOptions(adapt_minutes=2.0, device="cpu"))
    weights = str(out / "adapt" / "weights.pt")
    assert calls == ["sfm", "undistort", ("densify", "default"),
                     ("adapt", 2.0, "default", out / "adapt" / "weights.pt"), ("densify", weights)]
    assert (out / ".sdlmvs" / "adapt.json").exists()  # resumable like every stage
    assert (out / ".sdlmvs" / "densify_for_adapt.json").exists()
    assert (out / ".sdlmvs" / "unadapted_stereo" / "map.bin").read_text() == "default"  # for adapt_check
    assert scored == [rc.AdaptOptions().held_out_points] == [5]  # the check scores what adapt leaves out
    calls.clear()
    with pytest.raises(SdlmvsError, match="stop here"):  # a rerun resumes at the last densify
        rc.reconstruct(images, out, rc.ReconstructOptions(adapt_minutes=2.0, device="cpu"))
    assert calls == [("densify", weights)]
    args = build_parser().parse_args(["reconstruct", str(images), "-o", str(out), "--adapt", "2"])
    assert args.adapt == 2.0


@pytest.mark.parametrize("after,kept", [(0.85, True), (0.8, True), (0.75, False)])
def test_adapt_check_keeps_the_adapted_maps_only_if_the_tie_points_agree_as_well(tmp_path, monkeypatch, after, kept):
    from sdlmvs_colmap import reconstruct as rc

    stereo, unadapted = tmp_path / "dense" / "stereo", tmp_path / ".sdlmvs" / "unadapted_stereo"
    for folder, text in ((stereo, "adapted"), (unadapted, "unadapted")):
        (folder / "depth_maps").mkdir(parents=True)
        (folder / "depth_maps" / "a.bin").write_text(text)
    monkeypatch.setattr(rc, "tie_point_agreement",
                        lambda dense, held_out=None: {"within": after, "tolerance": 0.003, "held_out": held_out})
    res = rc._adapt_check(tmp_path, {"within": 0.8, "tolerance": 0.003, "held_out": 5}, unadapted, 5)
    assert res["kept"] is kept and res["after"]["within"] == after
    assert (stereo / "depth_maps" / "a.bin").read_text() == ("adapted" if kept else "unadapted")
    assert sorted(p.name for p in stereo.parent.iterdir()) == ["stereo"]  # no swap folders left
    # a run whose first densify came before the check: nothing to compare, adapted maps kept
    assert rc._adapt_check(tmp_path, None, tmp_path / "missing")["kept"] is True
    if not kept:  # nor when the first maps were scored on other tie points (all, before they were held out)
        (stereo / "depth_maps" / "a.bin").write_text("adapted")
        assert rc._adapt_check(tmp_path, {"within": 0.8, "tolerance": 0.003, "held_out": None}, unadapted, 5)["kept"]
        assert (stereo / "depth_maps" / "a.bin").read_text() == "adapted"


def test_adapt_check_finishes_a_restore_cut_short(tmp_path):
    from sdlmvs_colmap import reconstruct as rc

    dense = tmp_path / "dense"
    for name, text in (("stereo.unadapted", "unadapted"), ("stereo.adapted", "adapted")):
        (dense / name).mkdir(parents=True)
        (dense / name / "a.bin").write_text(text)
    assert rc._adapt_check(tmp_path, {"within": 0.8, "tolerance": 0.003, "held_out": 5}, tmp_path / "unadapted",
                           5)["kept"] is False
    assert sorted(p.name for p in dense.iterdir()) == ["stereo"]
    assert (dense / "stereo" / "a.bin").read_text() == "unadapted"


def test_tie_point_agreement_reads_the_maps_at_the_keypoints(tmp_path):
    """True depth maps agree with the scene's tie points; maps 2 % too deep do not."""
    from sdlmvs_colmap.adapt import tie_point_agreement
    from sdlmvs_colmap.io.colmap_bin import write_array

    root, cams = write_scene(tmp_path)
    maps = root / "dense" / "stereo" / "depth_maps"
    maps.mkdir(parents=True)
    for scale, expect in ((1.0, lambda w: w > 0.9), (1.02, lambda w: w < 0.05)):
        for c in cams:
            write_array(maps / f"{c['name']}.photometric.bin", scale * raycast(c["K"], c["cam_from_world"], W, H)[0])
        res = tie_point_agreement(root / "dense")
        assert res["observations"] > 100 and res["covered"] == 1.0
        assert expect(res["within"]), (scale, res)
    assert tie_point_agreement(root / "dense", "geometric")["within"] is None  # no such maps
    # the held-out share: only points whose id is a multiple of 5, which adapt's loss leaves out
    every = tie_point_agreement(root / "dense")["observations"]
    held = tie_point_agreement(root / "dense", held_out=5)["observations"]
    assert 0.1 * every < held < 0.3 * every


def test_adapt_trains_on_the_tie_points_the_check_does_not_score(tmp_path):
    import pycolmap

    from sdlmvs_colmap.adapt import tie_points

    root, _ = write_scene(tmp_path)
    rec = pycolmap.Reconstruction(str(root / "dense" / "sparse"))
    every, trained = tie_points(rec, 2.0), tie_points(rec, 2.0, held_out=5)
    ids = {i for i in rec.point3D_ids() if rec.point3D(i).error <= 2.0}
    assert sum(len(v) for v in trained.values()) < sum(len(v) for v in every.values())
    kept = {tuple(np.round(rec.point3D(i).xyz, 9)) for i in ids if i % 5}
    for name, pts in trained.items():
        assert {tuple(np.round(p, 9)) for p in pts} <= kept, name
