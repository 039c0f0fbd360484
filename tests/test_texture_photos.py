"""training/texture_photos.py: which files of each source become training textures (offline:
the package download is replaced by the files it would yield)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest


@pytest.fixture(scope="module")
def tp(training):
    return training("texture_photos")


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img)[1].tobytes()


def test_contrast_separates_texture_from_flat_tiles(tp):
    rng = np.random.default_rng(0)
    assert tp._contrast(_png(np.full((256, 256), 90, np.uint8))) == 0.0
    assert tp._contrast(_png(rng.integers(0, 255, (256, 256), dtype=np.uint8))) > 20
    assert tp._contrast(_png(rng.integers(0, 255, (64, 64), dtype=np.uint8))) == 0.0  # too small to judge
    assert tp._contrast(b"not an image") == 0.0


def test_debian_sources_keep_only_textured_photos(tp, tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    tex = _png(rng.integers(0, 255, (256, 256, 3), dtype=np.uint8))
    small, big = _png(rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)), tex
    flat = _png(np.full((256, 256, 3), 70, np.uint8))
    members = {
        "flightgear": {"city1.png": tex, "city1.mask.png": tex, "asphalt.png": flat, "sub/forest.png": tex},
        "plasma": {"Path/contents/images/1280x800.jpg": big, "Path/contents/images/1440x900.jpg": small,
                   "Path/metadata.desktop.png": tex, "Elarun/contents/images/2560x1600.png": tex},
        "mate": {"Dune.jpg": tex},
    }
    monkeypatch.setattr(tp, "_deb_members", lambda source, tmp: members[source])
    for source in members:
        tp._debian(source, tmp_path, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["flightgear_city1.png", "flightgear_sub_forest.png", "mate_Dune.jpg", "plasma_Path.jpg"]
    assert (tmp_path / "plasma_Path.jpg").read_bytes() == big  # the largest size of a wallpaper


def test_unknown_sources_are_refused(tp, tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["texture_photos.py", str(tmp_path), "--sources", "skimage,nope"])
    with pytest.raises(SystemExit, match="unknown source"):
        tp.main()
