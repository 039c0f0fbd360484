"""Shared fixtures: tiny synthetic datasets, written once per test session.

* ``tiny_whu``: a WHU-MVS root (2 scenes x 2 samples, 5 views, 256 x 128, GSD 0.1 m).
* ``tiny_flight``: a 12-image 640 x 480 drone flight (images/*.JPG with EXIF GPS,
  dsm_gt.tif, truth.json), seed 0.
* ``bench``, ``training``: load a ``bench/`` or ``training/`` script as a module
  (``bench("visibility")``, ``training("make_data")``).
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script_loader(folder: Path, on_path: bool):
    def load(name: str):
        if on_path:
            sys.path.insert(0, str(folder))  # bench scripts import their siblings
        spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses look their module up there
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture(scope="session")
def bench():
    return _script_loader(ROOT / "bench", on_path=True)


@pytest.fixture(scope="session")
def training():
    return _script_loader(ROOT / "training", on_path=False)


@pytest.fixture(scope="session")
def tiny_whu(tmp_path_factory):
    from sdlmvs_colmap.synth import TownOptions, WhuOptions, write_whu_dataset

    root = tmp_path_factory.mktemp("tiny_whu")
    opts = WhuOptions(width=256, height=128, samples_per_scene=2, town=TownOptions(size=140.0))
    write_whu_dataset(root, scenes=2, views=5, seed=0, options=opts)
    return root


@pytest.fixture(scope="session")
def tiny_flight(tmp_path_factory):
    from sdlmvs_colmap.synth import FlightOptions, write_flight

    root = tmp_path_factory.mktemp("tiny_flight")
    write_flight(root, FlightOptions(n_images=12, width=640, height=480, seed=0))
    return root


@pytest.fixture(scope="session", autouse=True)
def _torch_threads():
    """SDLMVS_TEST_THREADS=1 keeps torch from oversubscribing a machine that also trains."""
    import os

    import torch

    n = os.environ.get("SDLMVS_TEST_THREADS")
    if n:
        torch.set_num_threads(int(n))
    yield
