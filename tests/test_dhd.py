"""DHD: CLID / UD / SID hypotheses and the deformable range (paper Section III-C)."""
import pytest
import torch

from sdlmvs_colmap.model import DHD, SDLMVSConfig, clid_hypotheses, sid_hypotheses, uniform_hypotheses
from sdlmvs_colmap.model.dhd import depth_statistics


def _one(value):
    return torch.full((1, 1, 1), float(value))


@pytest.mark.parametrize("planes", [2, 8, 32])
def test_clid_symmetric_monotone_endpoints(planes):
    centre, half = _one(100.0), _one(3.0)
    r = clid_hypotheses(centre, half, planes)[0, :, 0, 0].double()
    assert r.shape == (planes,)
    assert torch.all(r[1:] > r[:-1])
    assert torch.allclose(r + r.flip(0), torch.full_like(r, 200.0))          # symmetric about D
    assert r[0].item() == pytest.approx(97.0) and r[-1].item() == pytest.approx(103.0)


def test_clid_spacing_grows_linearly_from_centre():
    planes, half = 8, 2.0
    m = planes // 2
    r = clid_hypotheses(_one(50.0), _one(half), planes)[0, :, 0, 0].double()
    upper = r[m:] - 50.0                                  # i = 1..m: half * i (i + 1) / (m (m + 1))
    expected = torch.tensor([half * i * (i + 1) / (m * (m + 1)) for i in range(1, m + 1)], dtype=torch.float64)
    assert torch.allclose(upper, expected, atol=1e-5)
    gaps = upper[1:] - upper[:-1]                          # 2 half (i + 1) / (m (m + 1)), i = 1..m-1
    assert torch.allclose(gaps[1:] - gaps[:-1], torch.full_like(gaps[1:], 2 * half / (m * (m + 1))), atol=1e-5)
    assert torch.all(gaps[1:] > gaps[:-1])


def test_clid_rejects_odd_planes():
    with pytest.raises(ValueError):
        clid_hypotheses(_one(1.0), _one(1.0), 7)


def test_uniform_and_sid():
    u = uniform_hypotheses(_one(10.0), _one(2.0), 5)[0, :, 0, 0]
    assert torch.allclose(u, torch.tensor([8.0, 9.0, 10.0, 11.0, 12.0]))
    s = sid_hypotheses(_one(10.0), _one(5.0), 6)[0, :, 0, 0].double()
    gaps = s[1:] - s[:-1]
    assert s[0].item() == pytest.approx(5.0, rel=1e-5) and s[-1].item() == pytest.approx(15.0, rel=1e-5)
    assert torch.all(gaps[1:] > gaps[:-1])                 # spacing increases with depth
    assert torch.allclose(s[1:] / s[:-1], (s[1] / s[0]).expand(5), rtol=1e-4)  # log-uniform


def test_sigma_is_true_standard_deviation():
    hyps = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)
    prob = torch.tensor([0.1, 0.2, 0.3, 0.4]).view(1, 4, 1, 1)
    depth, sigma = depth_statistics(prob, hyps)
    mean = 0.1 + 0.4 + 0.9 + 1.6
    var = sum(p * (h - mean) ** 2 for p, h in zip([0.1, 0.2, 0.3, 0.4], [1, 2, 3, 4]))
    assert depth.item() == pytest.approx(mean)
    assert sigma.item() == pytest.approx(var ** 0.5, rel=1e-5)


def test_dhd_range_deformable_fixed_and_floor():
    dmin, dmax = torch.tensor([100.0]), torch.tensor([148.0])
    prev = torch.full((1, 2, 2), 120.0)
    sigma = torch.tensor([[[1.0, 0.0], [2.0, 4.0]]])
    cfg = SDLMVSConfig(eta=2.0, range_floor=(1 / 96, 1 / 384), interval="clid")
    hyps, centre = DHD(cfg)(1, dmin, dmax, (4, 4), prev, sigma)
    assert hyps.shape == (1, 32, 4, 4)
    assert torch.allclose(centre, torch.full((1, 4, 4), 120.0))
    half = (hyps[:, -1] - hyps[:, 0]) / 2
    # top-left pixel of the x2 upsampling sees sigma = 1 -> half-width eta * sigma = 2 m
    assert half[0, 0, 0].item() == pytest.approx(2.0, rel=1e-5)
    assert half.min().item() >= 48.0 / 96 - 1e-5                      # floor
    fixed, _ = DHD(SDLMVSConfig(dhd_range=False, fixed_range=(1 / 6, 1 / 48)))(1, dmin, dmax, (4, 4), prev, sigma)
    assert torch.allclose((fixed[:, -1] - fixed[:, 0]) / 2, torch.full((1, 4, 4), 8.0))
    stage0, c0 = DHD(cfg)(0, dmin, dmax, (2, 3))
    assert torch.allclose(stage0[0, :, 1, 2], torch.linspace(100.0, 148.0, 48))
    assert torch.allclose(c0, torch.full((1, 2, 3), 124.0))
