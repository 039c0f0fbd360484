"""Training: the cascade loss, a tiny overfit, resumable checkpoints with their config."""
import dataclasses

import pytest
import torch

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model import SDLMVS, SDLMVSConfig
from sdlmvs_colmap.model.data import DataOptions, WhuDataset
from sdlmvs_colmap.model.weights import read_checkpoint
from sdlmvs_colmap.train import TrainOptions, cascade_loss, sigma_calibration_loss, train, train_step


def test_cascade_loss_weights_valid_pixels_only():
    gt = torch.tensor([[[10.0, 20.0], [0.0, 30.0]]])
    stages = [{"depth": torch.full((1, 2, 2), 12.0)}]
    loss, per = cascade_loss({"stages": stages}, gt, torch.tensor([5.0]), torch.tensor([25.0]), (2.0,))
    # valid: 10 and 20 (0 is invalid, 30 is beyond depth_max) -> mean(|12-10|, |12-20|) = 5
    assert per == [5.0] and loss.item() == pytest.approx(10.0)
    # per-pixel ranges (the scene slab): 20 falls below its pixel's range, 30 is inside its own
    lo, hi = torch.tensor([[[5.0, 21.0], [5.0, 5.0]]]), torch.tensor([[[25.0, 25.0], [25.0, 35.0]]])
    _, per = cascade_loss({"stages": stages}, gt, lo, hi, (2.0,))
    assert per == [10.0]


def test_sigma_term_regresses_sigma_onto_the_error_and_leaves_depth_alone():
    error = torch.tensor([0.1, 0.4, 2.0, -3.0])
    sigma = torch.full((4,), 1.0, requires_grad=True)
    opt = torch.optim.SGD([sigma], lr=0.04)
    for _ in range(400):
        opt.zero_grad()
        sigma_calibration_loss(sigma, error).backward()
        opt.step()
    assert torch.allclose(sigma.detach(), error.abs(), atol=0.02)   # minimiser: sigma = |error|
    # in the cascade loss the term adds sigma's misfit and sends no gradient into the depth
    gt = torch.tensor([[[10.0, 20.0]]])
    depth = torch.tensor([[[11.0, 20.5]]], requires_grad=True)
    sig = torch.tensor([[[0.25, 0.5]]], requires_grad=True)
    out = {"stages": [{"depth": depth, "sigma": sig}]}
    lo, hi = torch.tensor([5.0]), torch.tensor([25.0])
    plain, per = cascade_loss(out, gt, lo, hi, (2.0,))
    loss, per_s = cascade_loss(out, gt, lo, hi, (2.0,), sigma_weight=0.5)
    assert per == per_s == [0.75]
    # 2 * 0.5 * mean(|0.25 - 1|, |0.5 - 0.5|) = 0.375
    assert loss.item() - plain.item() == pytest.approx(0.375)
    g_plain = torch.autograd.grad(plain, depth)[0]
    g_depth, g_sigma = torch.autograd.grad(loss, (depth, sig))
    assert torch.equal(g_depth, g_plain)
    assert g_sigma[0, 0, 0] < 0 and g_sigma[0, 0, 1] == 0   # too small a sigma is pushed up


def test_overfits_one_tiny_sample(tiny_whu):
    torch.manual_seed(0)
    item = WhuDataset(tiny_whu, DataOptions(views=3, crop=(64, 32)))[0]
    b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    cfg = SDLMVSConfig(planes=(8, 8, 4))
    model = SDLMVS(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        out = model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])
        loss, _ = cascade_loss(out, b["depth"], b["depth_min"], b["depth_max"], cfg.loss_weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-5:]) * 5 <= losses[0], losses


def test_non_finite_gradients_skip_the_update(tiny_whu):
    item = WhuDataset(tiny_whu, DataOptions(views=3, crop=(64, 32)))[0]
    b = {k: v[None] for k, v in item.items() if torch.is_tensor(v)}
    model = SDLMVS(SDLMVSConfig(planes=(8, 8, 4))).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    *_, stepped = train_step(model, opt, scaler, b, torch.device("cpu"), "fp32")
    assert stepped
    trained = {k: v.clone() for k, v in model.state_dict().items()}
    assert any(not torch.equal(trained[k], v) for k, v in before.items())
    bad = dict(b, images=b["images"].clone())
    bad["images"][0, 1, :, 0, 0] = float("nan")      # one NaN pixel in a source
    *_, stepped = train_step(model, opt, scaler, bad, torch.device("cpu"), "fp32")
    assert not stepped
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())  # BatchNorm stats too
    assert all(torch.isfinite(g["exp_avg"]).all() for g in opt.state.values())


def test_train_resumes_and_embeds_config(tiny_whu, tmp_path):
    cfg = SDLMVSConfig(planes=(8, 8, 4), pss="off", dhd_range=False, interval="uniform")
    opts = TrainOptions(views=3, steps=2, crop=(64, 32), val_every=2, val_scenes=1, val_samples=1,
                        val_crop=(64, 32), snapshot_every=1)
    last = train(tiny_whu, tmp_path / "run", opts, cfg)
    ckpt = read_checkpoint(last)
    assert ckpt["step"] == 2 and ckpt["config"] == cfg.to_dict() and "optimizer" in ckpt
    assert (tmp_path / "run" / "snapshots" / "step_000002.pt").exists()
    assert len(ckpt["history"]) == 1 and ckpt["history"][0]["step"] == 2
    opts.steps = 3
    opts.lr = 1e-4                                                   # a resume may lower the lr
    ckpt2 = read_checkpoint(train(tiny_whu, tmp_path / "run", opts))   # config comes from the checkpoint
    assert ckpt2["step"] == 3
    assert all(g["lr"] == 1e-4 for g in ckpt2["optimizer"]["param_groups"])
    changed = {k: v for k, v in ckpt2["model"].items() if not torch.equal(v, ckpt["model"][k])}
    assert changed                                                   # it trained one more step
    with pytest.raises(SdlmvsError, match="config differs"):
        train(tiny_whu, tmp_path / "run", opts, SDLMVSConfig(planes=(8, 8, 4)))
    # the ZNCC prior has no weights: an --init checkpoint starts a run with it, a resume keeps it
    prior = dataclasses.replace(cfg, zncc_weight=10.0)
    opts.steps, opts.init = 4, str(last)
    ckpt3 = read_checkpoint(train(tiny_whu, tmp_path / "prior", opts, prior))
    assert ckpt3["config"] == prior.to_dict() and ckpt3["step"] == 4  # on from the init's step 3
    with pytest.raises(SdlmvsError, match="config differs"):
        train(tiny_whu, tmp_path / "prior", opts, cfg)


def test_train_cli_with_flight_augmentations(tiny_whu, tmp_path):
    """The CLI passes the flight-like augmentations through and records them in the checkpoint."""
    from sdlmvs_colmap.cli import main

    import cv2
    import numpy as np

    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "noise.png"), np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
    rc = main(["train", "--data", str(tiny_whu), "--out", str(tmp_path / "run"), "--views", "5",
               "--min-views", "3", "--scale-range", "0.5,1", "--colmap-range-prob", "0.5", "--steps", "2",
               "--slab-range-prob", "0.5", "--retexture", "1", "--texture-photos", str(photos),
               "--crop", "64x32", "--pss", "off", "--dhd-range", "off", "--interval", "uniform",
               "--val-every", "100", "--val-scenes", "1",
               "--val-crop", "64x32"])
    assert rc == 0
    ckpt = read_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["step"] == 2
    assert ckpt["train"]["min_views"] == 3 and tuple(ckpt["train"]["scale_range"]) == (0.5, 1.0)
    assert ckpt["train"]["colmap_range_prob"] == 0.5 and ckpt["train"]["slab_range_prob"] == 0.5
    assert ckpt["train"]["retexture"] == 1.0 and ckpt["train"]["texture_photos"] == str(photos)
    # the shipped default's cheaper PSS layout is a CLI choice, stored in the config
    rc = main(["train", "--data", str(tiny_whu), "--out", str(tmp_path / "pss"), "--views", "3", "--steps", "1",
               "--crop", "64x32", "--pss-stages", "1,2", "--pss-points", "2", "--val-every", "100",
               "--val-scenes", "1", "--val-crop", "64x32", "--cost", "gwc", "--cost-groups", "4,2,2"])
    cfg = read_checkpoint(tmp_path / "pss" / "last.pt")["config"]
    assert rc == 0 and tuple(cfg["pss_stages"]) == (1, 2) and cfg["pss_points"] == 2
    assert cfg["cost"] == "gwc" and tuple(cfg["cost_groups"]) == (4, 2, 2)
    from sdlmvs_colmap.model import load_model
    assert load_model(str(tmp_path / "pss" / "last.pt")).config.cost == "gwc"   # densify can use it
    with pytest.raises(SdlmvsError, match="min_views"):
        train(tiny_whu, tmp_path / "bad", TrainOptions(views=3, min_views=4, steps=1, crop=(64, 32)))


def test_extra_roots_add_training_scenes_and_keep_validation(tiny_whu):
    from sdlmvs_colmap.train import split_samples

    train1, val1 = split_samples(tiny_whu, 3, 1)
    train2, val2 = split_samples([tiny_whu, tiny_whu], 3, 1)
    assert [s.name for s in val2] == [s.name for s in val1] and val1
    assert len(train2) == len(train1) + len(train1) + len(val1)


def test_sigterm_saves_the_checkpoint(tiny_whu, tmp_path):
    """`kill` of a background training job (SIGINT is ignored there) keeps its finished steps."""
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "sdlmvs_colmap", "train", "--data", str(tiny_whu), "--out", str(run),
           "--steps", "100000", "--crop", "64x32", "--val-every", "100000", "--val-scenes", "1",
           "--pss", "off", "--dhd-range", "off", "--interval", "uniform", "--threads", "1"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    seen = ""
    deadline = time.monotonic() + 120
    while "3/100000" not in seen and time.monotonic() < deadline:  # a few steps done
        seen += proc.stderr.read(64)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-500:]
    step = read_checkpoint(run / "last.pt")["step"]
    assert step >= 3


def test_dataloader_workers_give_the_sequential_items(tiny_whu):
    from sdlmvs_colmap.train import _step_items

    ds = WhuDataset(tiny_whu, DataOptions(views=3, crop=(64, 32), random_crop=True, jitter=True, randomize=0.5))
    n = len(ds)
    seq = [it["name"] for it in _step_items(ds, 0, n - 2, n + 3, 0)]
    par = list(_step_items(ds, 0, n - 2, n + 3, 2))  # crosses an epoch boundary
    assert [it["name"] for it in par] == seq
    ref = list(_step_items(ds, 0, n - 2, n + 3, 0))
    assert all((a["images"] == b["images"]).all() for a, b in zip(par, ref))


def test_time_limit_stops_and_saves(tiny_whu, tmp_path):
    cfg = SDLMVSConfig(planes=(8, 8, 4), pss="off", dhd_range=False, interval="uniform")
    opts = TrainOptions(views=3, steps=1000, crop=(64, 32), val_every=1000, val_scenes=1, val_samples=1,
                        snapshot_every=0, threads=1, time_limit_s=0.0, precision="fp32")
    last = train(tiny_whu, tmp_path / "run", opts, cfg)
    assert read_checkpoint(last)["step"] == 1
