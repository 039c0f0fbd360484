"""adapt: self-supervised fine-tuning on a tiny analytic dense workspace (box on a checker plane)."""
import json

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
    good = photometric_loss(images, true, [H01], 0.85)
    bad = photometric_loss(images, true * 1.05, [H01], 0.85)
    assert float(good) < 0.5 * float(bad)
    d1 = torch.from_numpy(depths[1])[None]
    assert float(consistency_loss(true, d1, H01, 0.05)) < 1e-3
    assert float(consistency_loss(true * 1.05, d1, H01, 0.05)) > 0.02


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_adapt_lowers_its_loss_and_densify_uses_the_weights(scene, tmp_path, precision):
    root, _ = scene
    out = tmp_path / "w" / "adapted.pt"
    opts = AdaptOptions(minutes=60.0, max_steps=8, crop=(128, 96), max_size=320, lr=1e-3, held_crops=2,
                        device="cpu", precision=precision)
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


def test_no_dense_workspace_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SdlmvsError, match="no COLMAP dense workspace"):
        adapt(tmp_path, tmp_path / "w.pt")
    assert main(["adapt", str(tmp_path / "missing"), "-o", str(tmp_path / "w.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sdlmvs: error:") and "\n" not in err
    assert not (tmp_path / "w.pt").exists()


def test_reconstruct_adapts_between_undistort_and_densify(tmp_path, monkeypatch):
    """``reconstruct --adapt M``: one stage after undistort; densify gets the adapted weights."""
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
        raise SdlmvsError("stop here")

    monkeypatch.setattr(rc, "run_sfm", fake_sfm)
    monkeypatch.setattr(rc, "undistort", lambda out, opts: calls.append("undistort") or {})
    monkeypatch.setattr(rc, "adapt", fake_adapt)
    monkeypatch.setattr(rc, "densify", fake_densify)
    out = tmp_path / "out"
    with pytest.raises(SdlmvsError, match="stop here"):
        rc.reconstruct(images, out, rc.ReconstructOptions(adapt_minutes=2.0, device="cpu"))
    weights = str(out / "adapt" / "weights.pt")
    assert calls == ["sfm", "undistort", ("adapt", 2.0, "default", out / "adapt" / "weights.pt"),
                     ("densify", weights)]
    assert (out / ".sdlmvs" / "adapt.json").exists()  # resumable like every stage
    args = build_parser().parse_args(["reconstruct", str(images), "-o", str(out), "--adapt", "2"])
    assert args.adapt == 2.0
