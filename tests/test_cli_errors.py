"""Bad input through the real command line: one clear line on stderr, exit code != 0, no traceback."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def sdlmvs(*args, cwd=None, timeout=300):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "sdlmvs_colmap", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env=env)


def assert_clean_error(proc, *needles):
    assert proc.returncode != 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("sdlmvs: ")]
    assert len(errors) == 1, proc.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]


def _noise_images(folder: Path, n: int, size=(320, 240), seed=0):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        # Independent noise per image: texture everywhere, but nothing shared between images.
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(folder / f"n{i}.jpg")
    return folder


def test_missing_path(tmp_path):
    assert_clean_error(sdlmvs("reconstruct", tmp_path / "nope", "-o", tmp_path / "out"), "does not exist")


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    assert_clean_error(sdlmvs("reconstruct", tmp_path / "empty", "-o", tmp_path / "out"), "no images")


def test_folder_without_images(tmp_path):
    d = tmp_path / "docs"
    d.mkdir()
    (d / "notes.txt").write_text("not a photo")
    assert_clean_error(sdlmvs("reconstruct", d, "-o", tmp_path / "out"), "no images")
    assert not (tmp_path / "out").exists()


def test_single_image(tmp_path):
    d = _noise_images(tmp_path / "one", 1)
    assert_clean_error(sdlmvs("reconstruct", d, "-o", tmp_path / "out"), "only 1 image")


def test_images_without_overlap(tmp_path):
    d = _noise_images(tmp_path / "noise", 4)
    proc = sdlmvs("reconstruct", d, "-o", tmp_path / "out")
    assert_clean_error(proc)
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("sdlmvs: ")][0]
    # Either no model at all, or too few registered: both must say why.
    assert "registered" in line or "could not build a model" in line, line
    assert sorted(p.name for p in d.iterdir()) == [f"n{i}.jpg" for i in range(4)]


def test_output_inside_input_refused(tmp_path):
    d = _noise_images(tmp_path / "imgs", 3)
    assert_clean_error(sdlmvs("reconstruct", d, "-o", d / "out"), "inside the input folder")
    assert not (d / "out").exists()


def test_output_folder_with_other_content_refused(tmp_path):
    d = _noise_images(tmp_path / "imgs", 3)
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.docx").write_text("precious")
    assert_clean_error(sdlmvs("reconstruct", d, "-o", out), "--force")
    assert sorted(p.name for p in out.iterdir()) == ["thesis.docx"]


def test_output_folder_of_another_project_refused(tmp_path):
    from sdlmvs_colmap.atomic import write_json

    a, b = _noise_images(tmp_path / "a", 3), _noise_images(tmp_path / "b", 3, seed=1)
    out = tmp_path / "out"
    write_json(out / ".sdlmvs" / "project.json", {"images": str(a.resolve())})
    assert_clean_error(sdlmvs("reconstruct", b, "-o", out), "different folder")


def test_not_enough_disk_space(tmp_path, monkeypatch):
    import shutil

    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct

    d = _noise_images(tmp_path / "imgs", 3)
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=10 * 2**20))
    with pytest.raises(SdlmvsError, match="not enough disk space"):
        reconstruct(d, tmp_path / "out", ReconstructOptions(weights=None))
    assert not (tmp_path / "out").exists()


def test_cuda_without_cuda(tmp_path, monkeypatch):
    import torch

    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.reconstruct import ReconstructOptions, reconstruct

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    d = _noise_images(tmp_path / "imgs", 3)
    with pytest.raises(SdlmvsError, match="CUDA"):
        reconstruct(d, tmp_path / "out", ReconstructOptions(device="cuda"))
    assert not (tmp_path / "out").exists()


def test_missing_weights_file_checked_before_work(tmp_path):
    d = _noise_images(tmp_path / "imgs", 3)
    assert_clean_error(sdlmvs("reconstruct", d, "-o", tmp_path / "out", "--weights", tmp_path / "nope.pt"),
                       "weights file not found")
    assert not (tmp_path / "out").exists()


def test_corrupt_weights_file(tmp_path):
    from sdlmvs_colmap.model import load_model

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 1000)
    from sdlmvs_colmap.errors import SdlmvsError

    with pytest.raises(SdlmvsError, match="not a readable"):
        load_model(bad)


def test_shipped_weights_checksum_mismatch(tmp_path):
    import json
    import shutil

    from sdlmvs_colmap.errors import SdlmvsError
    from sdlmvs_colmap.model.weights import WEIGHTS_DIR, resolve_weights

    fake = tmp_path / "weights"
    shutil.copytree(WEIGHTS_DIR, fake)
    registry = json.loads((fake / "weights.json").read_text())
    for name in ("default", "baseline"):
        (fake / f"{name}.pt").write_bytes(b"tampered")
        registry.setdefault(name, {})["sha256"] = "0" * 64
    (fake / "weights.json").write_text(json.dumps(registry))
    with pytest.raises(SdlmvsError, match="sha256 mismatch"):
        resolve_weights("default", fake)


def test_densify_on_non_workspace(tmp_path):
    (tmp_path / "random").mkdir()
    assert_clean_error(sdlmvs("densify", tmp_path / "random"), "dense workspace")


def test_debug_shows_traceback(tmp_path):
    proc = sdlmvs("--debug", "reconstruct", tmp_path / "nope", "-o", tmp_path / "out")
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr


def test_bad_gcp_file_fails_before_any_work(tmp_path):
    photos = _noise_images(tmp_path / "photos", 3)
    gcp = tmp_path / "gcp_list.txt"
    gcp.write_text("EPSG:32615\n1 2 3 4 five a.jpg\n")
    proc = sdlmvs("sfm", photos, "-o", tmp_path / "ws", "--gcp", gcp)
    assert_clean_error(proc, "gcp_list.txt:2", "must be numbers")
    assert not (tmp_path / "ws").exists()
    proc = sdlmvs("reconstruct", photos, "-o", tmp_path / "out", "--checkpoints", "A,B")
    assert_clean_error(proc, "checkpoints need a GCP file")


def test_focal_from_relative_altitude_contradicts_fixed_intrinsics(tmp_path):
    photos = _noise_images(tmp_path / "photos", 3)
    proc = sdlmvs("sfm", photos, "-o", tmp_path / "ws", "--fixed-intrinsics", "--focal-from-relative-altitude")
    assert_clean_error(proc, "--fixed-intrinsics", "one of them")
    assert not (tmp_path / "ws").exists()
