"""``sdlmvs synth`` verb."""
from __future__ import annotations

import json

from sdlmvs_colmap.cli import main
from sdlmvs_colmap.io import whu


def test_synth_whu_and_flight_verbs(tmp_path, capsys):
    rc = main(["-q", "synth", "whu", str(tmp_path / "w"), "--scenes", "1", "--views", "3", "--samples", "1",
               "--width", "96", "--height", "48", "--seed", "3", "--format", "luojia"])
    assert rc == 0
    assert [s.scene for s in whu.list_samples(tmp_path / "w", n_views=3)] == ["strip_s3_000"] * 3
    rc = main(["-q", "synth", "flight", str(tmp_path / "f"), "--n-images", "3", "--width", "96",
               "--height", "72", "--alt-drift", "2"])
    assert rc == 0
    truth = json.loads((tmp_path / "f" / "truth.json").read_text())
    assert [r["name"] for r in truth["images"]] == ["IMG_0001.JPG", "IMG_0002.JPG", "IMG_0003.JPG"]


def test_synth_bad_input_is_one_line_error(tmp_path, capsys):
    rc = main(["synth", "flight", str(tmp_path / "f"), "--n-images", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == ["sdlmvs: error: a flight needs at least 2 images, got 1"]
    rc = main(["synth", "whu", str(tmp_path / "w"), "--width", "4"])
    assert rc == 2 and "width" in capsys.readouterr().err
