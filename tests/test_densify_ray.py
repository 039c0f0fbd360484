"""densify on Ray: the maps of a serial run, a killed worker retried, clear connection errors.

One local Ray instance (2 CPUs) serves the whole module: starting Ray takes seconds.
"""
import os
import shutil
import signal
import subprocess
import sys

import pytest
import torch

import test_densify
from sdlmvs_colmap.densify import DensifyOptions, densify
from sdlmvs_colmap.errors import SdlmvsError
from test_densify import GRID, OracleModel, build_workspace, checker, plane_raycast


@pytest.fixture(scope="module")
def local_ray():
    from sdlmvs_colmap.distributed import connect

    started = connect("local", num_cpus=2)  # before anything imports ray: loopback only
    import ray

    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    # Ray workers cannot import the test modules: send their classes and functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.cloudpickle.register_pickle_by_value(test_densify)
    yield
    if started:
        ray.shutdown()


def _maps(stereo):
    return {p.relative_to(stereo): p.read_bytes() for p in sorted(stereo.rglob("*.bin"))}


def _serial_and_ray(tmp_path, opts, serial_model=None, ray_model=None):
    root, _ = build_workspace(tmp_path / "serial", plane_raycast, checker, GRID)
    shutil.copytree(root, tmp_path / "ray")
    threads = torch.get_num_threads()
    torch.set_num_threads(opts.ray_threads)  # the thread count changes float sums: match the workers'
    try:
        densify(root, opts, model=serial_model)
    finally:
        torch.set_num_threads(threads)
    import dataclasses

    res = densify(tmp_path / "ray", dataclasses.replace(opts, ray="local"), model=ray_model)
    return tmp_path / "serial" / "dense" / "stereo", tmp_path / "ray" / "dense" / "stereo", res


def test_ray_maps_are_bit_identical_to_a_serial_run(tmp_path, local_ray):
    # the real (fixed-seed random-init) network, so the comparison covers inference itself
    opts = DensifyOptions(views=3, max_size=64, weights=None, device="cpu")
    serial, on_ray, res = _serial_and_ray(tmp_path, opts)
    assert len(res.computed) == len(GRID) and res.mean_valid_photometric > 0
    a, b = _maps(serial), _maps(on_ray)
    assert len(a) == 6 * len(GRID) and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert (serial / "densify.json").read_text() == (on_ray / "densify.json").read_text()
    # a rerun on Ray resumes: nothing is recomputed
    again = densify(tmp_path / "ray", DensifyOptions(views=3, max_size=64, weights=None, device="cpu", ray="local"))
    assert again.computed == [] and len(again.reused) == len(GRID)


class KillOnce(OracleModel):
    """The oracle, but the first forward pass anywhere kills its own worker process."""

    def __init__(self, marker):
        super().__init__(plane_raycast)
        self.marker = marker

    def forward(self, *args, **kwargs):
        if not self.marker.exists():
            self.marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)  # as a crashed or preempted node would
        return super().forward(*args, **kwargs)


def test_a_worker_killed_mid_run_is_retried_and_the_maps_are_unchanged(tmp_path, local_ray):
    marker = tmp_path / "killed"
    opts = DensifyOptions(views=3, max_size=64, device="cpu")
    serial, on_ray, res = _serial_and_ray(tmp_path, opts, OracleModel(plane_raycast), KillOnce(marker))
    assert marker.exists()  # a worker did die
    assert len(res.computed) == len(GRID)
    a, b = _maps(serial), _maps(on_ray)
    assert a.keys() == b.keys() and [k for k in a if a[k] != b[k]] == []
    assert not [p for p in on_ray.rglob(".*") if p.is_file()]  # no half-written temporaries


def test_bad_ray_addresses_are_one_line_errors(tmp_path):
    from sdlmvs_colmap.distributed import _host_port

    with pytest.raises(SdlmvsError, match="expected local, auto or HOST:PORT"):
        _host_port("somewhere")
    root, _ = build_workspace(tmp_path, plane_raycast, checker, GRID[:3])
    # a fresh process: this one may already be connected to the module's Ray instance
    proc = subprocess.run([sys.executable, "-m", "sdlmvs_colmap", "densify", str(root), "--views", "3",
                           "--max-size", "64", "--weights", "baseline", "--device", "cpu",
                           "--ray", "127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert lines[-1].startswith("sdlmvs: error: cannot reach the Ray cluster at 127.0.0.1:9 (")
    assert "Traceback" not in proc.stderr


def test_a_workspace_the_workers_cannot_see_is_one_clear_error(tmp_path, local_ray):
    from sdlmvs_colmap.densify import DensifyJob
    from sdlmvs_colmap.distributed import RayOptions, run_job

    job = DensifyJob(dense=tmp_path / "elsewhere", views={}, selections={}, max_size=64, device="cpu",
                     weights=None, model=None, min_consistent=2, max_reproj_px=1.0, max_rel_depth=0.01)
    with pytest.raises(SdlmvsError, match=r"elsewhere is not visible on Ray node .*: the workspace must be"):
        run_job(job, [("filter", "img_00.png", ())], RayOptions(max_retries=0))


def test_split_blocks_sfm_and_fusion_as_ray_tasks_match_serial(tmp_path, local_ray):
    """Split-merge's block SfM and fusion on two Ray workers: both blocks registered and
    georeferenced as a serial run does it (COLMAP is not bit-reproducible across processes:
    a few points differ), and the fused clouds identical to a serial fusion's."""
    import dataclasses

    import numpy as np
    import pycolmap

    from sdlmvs_colmap.distributed import RayOptions, run_job
    from sdlmvs_colmap.sfm import SfmOptions
    from sdlmvs_colmap.split import BlockJob, _link_photos
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    write_flight(tmp_path / "flight", FlightOptions(n_images=8, width=400, height=300, seed=3))
    files = {p.name: p for p in (tmp_path / "flight" / "images").iterdir()}
    names = sorted(files)
    blocks = {"b00": names[:6], "b01": names[2:]}
    sfm = SfmOptions(refine_intrinsics=False, num_threads=1)
    for root in ("serial", "ray"):
        for b, imgs in blocks.items():
            _link_photos(files, imgs, tmp_path / root / b / "photos")
    serial = {b: BlockJob(tmp_path / "serial", sfm, None).sfm(b) for b in blocks}
    done = run_job(BlockJob(tmp_path / "ray", sfm, None), [("sfm", b, ()) for b in blocks],
                   RayOptions(address="local", workers=2), what="block sfm")["sfm"]
    for b in blocks:
        assert (tmp_path / "ray" / b / ".sdlmvs" / "sfm.json").exists()  # resumable: the block's marker
        assert done[b]["n_registered"] == serial[b]["n_registered"] == len(blocks[b])
        assert abs(done[b]["n_points"] - serial[b]["n_points"]) <= 0.05 * serial[b]["n_points"]
        a, r = (pycolmap.Reconstruction(str(tmp_path / root / b / "sparse")) for root in ("serial", "ray"))
        ca = np.array([a.image(i).projection_center() for i in sorted(a.reg_image_ids())])
        cr = np.array([r.image(i).projection_center() for i in sorted(r.reg_image_ids())])
        assert np.abs(cr - ca).max() < 0.25  # metres: the same registration (its GPS noise is metres)
    # a rerun finds every block done and runs nothing
    again = BlockJob(tmp_path / "ray", dataclasses.replace(sfm, seed=99), None).sfm("b00")
    assert again["n_points"] == done["b00"]["n_points"]

    # the blocks' fusions as Ray tasks: the clouds of a serial fusion, byte for byte
    from sdlmvs_colmap.fusion import FusionOptions
    from sdlmvs_colmap.undistort import UndistortOptions, undistort

    for b in blocks:
        ws = tmp_path / "serial" / b
        undistort(ws, UndistortOptions(max_size=160))
        densify(ws, DensifyOptions(views=3, max_size=160, device="cpu"))
    shutil.copytree(tmp_path / "serial", tmp_path / "fuse_ray", symlinks=True)
    fusion = FusionOptions(write_laz=False)
    serial_fused = {b: BlockJob(tmp_path / "serial", sfm, fusion).fuse(b) for b in blocks}
    ray_fused = run_job(BlockJob(tmp_path / "fuse_ray", sfm, fusion), [("fuse", b, ()) for b in blocks],
                        RayOptions(address="local", workers=2), what="block fuse")["fuse"]
    for b in blocks:
        assert ray_fused[b]["n_points"] == serial_fused[b]["n_points"] > 100
        ply = b + "/fused.ply"
        assert (tmp_path / "fuse_ray" / ply).read_bytes() == (tmp_path / "serial" / ply).read_bytes()
