"""densify on local worker processes (pool.py): the maps of a serial run, a dead worker's
clear error and resumption, and how many workers "auto" starts."""
import shutil

import pytest
import torch

from sdlmvs_colmap import pool
from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.errors import SdlmvsError
from test_densify import GRID, build_workspace, checker, plane_raycast
from test_densify_ray import KillOnce, _maps


def test_pool_maps_are_bit_identical_to_a_serial_run(tmp_path, monkeypatch):
    monkeypatch.setattr(pool, "cpu_cores", lambda: 2)  # 2 workers x 1 thread on any machine
    root, _ = build_workspace(tmp_path / "serial", plane_raycast, checker, GRID)
    shutil.copytree(root, tmp_path / "pool")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' thread count: float sums depend on it
    try:
        # the real network (fixed-seed random init), so the comparison covers inference itself
        densify(root, DensifyOptions(views=3, max_size=64, weights=None, device="cpu", workers=1))
    finally:
        torch.set_num_threads(threads)
    res = densify(tmp_path / "pool", DensifyOptions(views=3, max_size=64, weights=None, device="cpu", workers=2))
    assert len(res.computed) == len(GRID) and res.mean_valid_geometric > 0
    a, b = _maps(tmp_path / "serial" / "dense" / "stereo"), _maps(tmp_path / "pool" / "dense" / "stereo")
    assert len(a) == 6 * len(GRID) and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    again = densify(tmp_path / "pool", DensifyOptions(views=3, max_size=64, weights=None, device="cpu", workers=2))
    assert again.computed == [] and len(again.reused) == len(GRID)


def test_a_dead_worker_is_a_clear_error_and_a_rerun_resumes(tmp_path):
    root, _ = build_workspace(tmp_path, plane_raycast, checker, GRID)
    opts = DensifyOptions(views=3, max_size=64, device="cpu", workers=2)
    with pytest.raises(SdlmvsError, match="worker process died.*rerun to resume"):
        densify(root, opts, model=KillOnce(tmp_path / "killed"))
    res = densify(root, opts, model=KillOnce(tmp_path / "killed"))  # marker there: no more kills
    assert len(res.computed) + len(res.reused) == len(GRID) and res.computed  # the rest, not all again
    assert not list((root / "dense" / "stereo").rglob("*.tmp*"))


def test_auto_workers(monkeypatch):
    monkeypatch.setattr(pool, "cpu_cores", lambda: 2)
    assert pool.auto_workers(40, 1.0) == 2
    assert pool.auto_workers(8, 1.0) == 2
    assert pool.auto_workers(7, 1.0) == 1  # four images a worker, or it is not worth starting them
    assert pool.auto_workers(40, 1e18) == 1  # no memory for a second one
    monkeypatch.setattr(pool, "cpu_cores", lambda: 16)
    assert pool.auto_workers(1000, 1.0) == 4


def test_workers_must_be_positive(tmp_path):
    root, _ = build_workspace(tmp_path, plane_raycast, checker, GRID)
    with pytest.raises(SdlmvsError, match="workers must be at least 1"):
        densify(root, DensifyOptions(views=3, max_size=64, weights=None, device="cpu", workers=0))
