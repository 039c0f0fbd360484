"""bench/classical_floor.py (ZNCC plane sweep) and bench/ablation.py's --family switch."""
from __future__ import annotations

import json

import numpy as np
import torch

from sdlmvs_colmap.evaluate import depth_metrics

def _plane_views(z: float = 50.0, f: float = 200.0, base: float = 8.0, w: int = 96, h: int = 64):
    """A textured plane at depth ``z``, seen fronto-parallel by a reference and two sources
    shifted by -base / +base along x. Returns images (3, 3, H, W), K (3, 3, 3), T (3, 4, 4)."""
    import cv2

    rng = np.random.default_rng(1)
    texel = 0.05  # metres; the texture covers 60 m x 40 m
    tex = sum(cv2.resize(rng.random((int(40 / texel / s), int(60 / texel / s))).astype(np.float32),
                         (int(60 / texel), int(40 / texel)), interpolation=cv2.INTER_CUBIC) for s in (4, 16))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    images, Ts = [], []
    for cx in (0.0, -base, base):
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        X = (u - K[0, 2]) * z / f + cx + 30.0  # world x of the plane point, texture origin at -30 m
        Y = (v - K[1, 2]) * z / f + 20.0
        img = cv2.remap(tex, (X / texel).astype(np.float32), (Y / texel).astype(np.float32), cv2.INTER_LINEAR)
        images.append(np.repeat(img[None] / 2, 3, 0))
        T = np.eye(4)
        T[0, 3] = -cx  # camera at (cx, 0, 0), looking along +z
        Ts.append(T)
    return (torch.from_numpy(np.stack(images)).float(), torch.from_numpy(np.stack([K] * 3)).float(),
            torch.from_numpy(np.stack(Ts)).float())


def test_zncc_floor_recovers_a_fronto_parallel_plane(bench):
    floor = bench("classical_floor")
    images, Ks, Ts = _plane_views()
    planes = floor.depth_planes(40.0, 60.0, 0.1, 384)
    assert len(planes) == 201
    (depth, score), = floor.plane_sweep_zncc(images, Ks, Ts, planes)
    gt = np.full(depth.shape, 50.0)
    m = depth_metrics(depth, gt, 40.0, 60.0, 0.1)
    guess = np.random.default_rng(0).uniform(40.0, 60.0, gt.shape)
    r = depth_metrics(guess, gt, 40.0, 60.0, 0.1)
    assert m["completeness"] > 0.9 and m["acc_0.6m"] > 0.9 and m["mae"] < 0.3
    assert r["acc_0.6m"] < 0.1 and m["mae"] < r["mae"] / 10
    assert np.median(score[depth > 0]) > 0.9


def test_ablation_family_switch(tmp_path, capsys, bench):
    ablation = bench("ablation")
    args = ["--test-root", str(tmp_path / "a"), "--test-root-b", str(tmp_path / "b"), "--scenes", "1",
            "--samples-per-scene", "1", "--limit", "1", "--views", "3", "--size", "128x64", "--threads", "2"]
    ablation.main(args + ["--family", "both"])
    out = json.loads(capsys.readouterr().out)
    assert set(out["families"]) == {"A", "B"}
    assert out["families"]["A"]["test_seed"] == 7000 and out["families"]["B"]["test_seed"] == 9100
    for fam in out["families"].values():
        for model in ("default", "baseline", "zncc_floor"):
            r = fam["results"][model]["3_views"]
            assert r["n_images"] == 1 and np.isfinite(r["mae"])
        assert "mae_ratio_default_over_zncc" in fam["targets"]["3_views"]
    ablation.main(args + ["--family", "B"])  # reuses the written set
    assert set(json.loads(capsys.readouterr().out)["families"]) == {"B"}
