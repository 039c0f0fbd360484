"""The paper's depth metrics against a hand-computed example, and evaluate() end to end."""
import json
import math

import numpy as np
import pytest
import torch

from sdlmvs_colmap.cli import main
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.evaluate import EvalOptions, average, depth_metrics, evaluate, ranking_auc, sigma_auc
from sdlmvs_colmap.model import SDLMVSConfig, load_model


def test_metrics_hand_computed():
    # depth range [100, 200], interval 0.1 m -> outlier bound 10 m, 3 intervals = 0.3 m
    gt = np.array([[150.0, 150.0, 150.0, 150.0],
                   [150.0, 150.0, 0.0, 250.0]])
    pred = np.array([[150.2, 150.5, 151.0, 170.0],
                     [0.0, np.nan, 150.0, 250.0]])
    m = depth_metrics(pred, gt, 100.0, 200.0, 0.1)
    # valid: the 6 pixels with gt = 150 (0 is invalid, 250 is out of range)
    # errors: 0.2, 0.5, 1.0, 20 (outlier), no estimate, no estimate
    assert m["mae"] == pytest.approx((0.2 + 0.5 + 1.0) / 3)
    assert m["acc_0.6m"] == pytest.approx(2 / 6)
    assert m["acc_3interval"] == pytest.approx(1 / 6)
    assert m["completeness"] == pytest.approx(4 / 6)


def test_metrics_average_over_images_and_empty_images():
    rows = [depth_metrics(np.full((2, 2), 10.5), np.full((2, 2), 10.0), 5, 20, 0.1),
            depth_metrics(np.full((2, 2), 10.1), np.full((2, 2), 10.0), 5, 20, 0.1),
            depth_metrics(np.ones((2, 2)), np.zeros((2, 2)), 5, 20, 0.1)]
    assert math.isnan(rows[2]["mae"])
    avg = average(rows)
    assert avg["mae"] == pytest.approx(0.3)          # per-image means (0.5, 0.1), then averaged
    assert avg["acc_0.6m"] == pytest.approx(1.0) and avg["acc_3interval"] == pytest.approx(0.5)
    with pytest.raises(SdlmvsError):
        depth_metrics(np.ones((2, 2)), np.ones((3, 2)), 0, 1, 0.1)


def test_sigma_auc_ranks_the_right_pixels():
    assert ranking_auc(np.array([True, True, False, False]), np.array([4.0, 3.0, 2.0, 1.0])) == 1.0
    assert ranking_auc(np.array([True, False]), np.array([1.0, 1.0])) == 0.5      # a tie
    assert ranking_auc(np.array([True, True]), np.array([1.0, 2.0])) is None
    gt = np.array([[100.0, 100.0, 100.0, 100.0, 0.0]])
    pred = np.array([[100.1, 100.2, 103.0, 99.0, 50.0]])      # right, right, wrong, wrong, invalid
    assert sigma_auc(pred, np.array([[0.1, 0.3, 0.2, 0.5, 9.0]]), gt, 50, 150) == 0.75
    assert sigma_auc(pred, np.array([[0.1, 0.2, 0.3, 0.5, 0.0]]), gt, 50, 150) == 1.0
    assert math.isnan(sigma_auc(pred[:, :2], np.ones((1, 2)), gt[:, :2], 50, 150))


def test_evaluate_on_tiny_set(tiny_whu, tmp_path):
    model = load_model(None, config=SDLMVSConfig(planes=(8, 8, 4)))
    result = evaluate(tiny_whu, EvalOptions(views=3, limit=2), model=model)
    assert set(result) == {"mae", "acc_0.6m", "acc_3interval", "completeness", "sigma_auc", "n_images",
                           "seconds_per_image", "seen"}
    assert 0 <= result["sigma_auc"] <= 1 or math.isnan(result["sigma_auc"])
    assert result["n_images"] == 2 and result["completeness"] == pytest.approx(1.0)
    assert 0 < result["mae"] < 20 and result["seconds_per_image"] > 0
    seen = result["seen"]
    assert set(seen) == {"mae", "acc_0.6m", "acc_3interval", "completeness"}
    assert 0 < seen["completeness"] <= 1 and seen["acc_0.6m"] <= result["acc_0.6m"] + 1e-9


def test_seen_metrics_drop_the_depths_no_source_sees(tiny_whu):
    """A model whose sources output says nobody sees the left half: the seen metrics are
    those of the right half alone."""
    base = load_model(None, config=SDLMVSConfig(planes=(8, 8, 4)))

    class LeftUnseen(torch.nn.Module):
        stride = base.stride

        def forward(self, images, *args):
            out = base(images, *args)
            out["sources"][..., : images.shape[-1] // 2] = 0
            out["sources"][..., images.shape[-1] // 2:] = 2
            return out

    result = evaluate(tiny_whu, EvalOptions(views=3, limit=1), model=LeftUnseen())
    assert result["seen"]["completeness"] == pytest.approx(0.5, abs=0.1)
    assert result["completeness"] == pytest.approx(1.0)


def test_cli_evaluate_writes_json_and_rejects_missing_weights(tiny_whu, tmp_path, capsys):
    weights = tmp_path / "w.pt"
    cfg = SDLMVSConfig(planes=(8, 8, 4), pss="off")
    torch.save({"config": cfg.to_dict(), "model": load_model(None, config=cfg).state_dict()}, weights)
    out = tmp_path / "m.json"
    rc = main(["evaluate", "--data", str(tiny_whu), "--views", "3", "--weights", str(weights),
               "--limit", "1", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["n_images"] == 1 and "MAE" in capsys.readouterr().out
    assert main(["evaluate", "--data", str(tiny_whu), "--views", "3", "--weights", str(weights),
                 "--limit", "1", "--json", str(out), "--test-passes", "2"]) == 0
    flipped = json.loads(out.read_text())
    assert flipped["n_images"] == 1 and flipped["mae"] != data["mae"]  # a second opinion per pixel
    assert main(["evaluate", "--data", str(tiny_whu), "--weights", str(tmp_path / "none.pt"),
                 "--json", str(out)]) == 2
