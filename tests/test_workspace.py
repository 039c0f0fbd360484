"""Dense workspace reader: layout detection, COLMAP K conversion, maps, georef."""
import logging
import shutil

import numpy as np
import pycolmap
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.geometry import backproject
from sdlmvs_colmap.io.colmap_bin import write_array
from sdlmvs_colmap.workspace import open_workspace

from _dense_fixture import EPSG, OFFSET, gt_height, write_dense_workspace


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return write_dense_workspace(tmp_path_factory.mktemp("ws"), depth_scale=0.5)


def test_ws_or_dense_folder_and_georef(ws):
    a, b = open_workspace(ws), open_workspace(ws / "dense")
    assert [v.name for v in a.views] == [v.name for v in b.views] == [f"img_{i:02d}.png" for i in range(6)]
    assert a.georef.epsg == b.georef.epsg == EPSG
    np.testing.assert_array_equal(a.georef.offset, OFFSET)
    assert a.depth_type == "geometric"


def test_colmap_K_becomes_pixel_centre_and_scales_to_the_map(ws):
    view = open_workspace(ws).views[0]
    # The fixture's COLMAP principal point is (80, 60) for a 160 x 120 image.
    assert view.K[0, 2] == pytest.approx(79.5) and view.K[1, 2] == pytest.approx(59.5)
    Kd = view.K_at(80, 60)
    assert Kd[0, 0] == pytest.approx(60.0) and Kd[0, 2] == pytest.approx(39.5)


def test_half_resolution_depth_backprojects_onto_the_scene(ws):
    w = open_workspace(ws)
    for view in w.views:
        depth = w.read_depth(view)
        assert depth.shape == (60, 80)
        pts = backproject(depth, view.K_at(80, 60), view.cam_from_world)
        flat = np.abs(w.read_normal(view, depth.shape)[..., 2]) > 0.99  # roof and ground pixels
        assert flat.mean() > 0.8
        err = pts[flat, 2] - gt_height(pts[flat, 0], pts[flat, 1])
        # Edge pixels of the roof may land a hair outside the box; the rest is exact.
        assert np.mean(np.abs(err) < 1e-3) > 0.98


def test_optional_maps_and_shape_mismatch(ws, tmp_path, caplog):
    w = open_workspace(shutil.copytree(ws, tmp_path / "ws"))
    view = w.views[0]
    shape = w.read_depth(view).shape
    assert w.read_confidence(view, shape).shape == shape
    assert np.allclose(w.read_sigma(view, shape), 0.05)
    write_array(w.stereo / "sigma_maps" / f"{view.name}.bin", np.ones((10, 10), np.float32))
    with caplog.at_level(logging.WARNING, logger="sdlmvs_colmap"):
        assert w.read_sigma(view, shape) is None
    assert "does not match" in caplog.text
    (w.stereo / "confidence_maps" / f"{view.name}.bin").unlink()
    assert w.read_confidence(view, shape) is None
    assert w.read_image(view, (6, 8)).shape == (6, 8, 3)


def test_missing_depth_maps_are_skipped_then_an_error(ws, tmp_path, caplog):
    root = shutil.copytree(ws, tmp_path / "ws")
    depth_dir = root / "dense/stereo/depth_maps"
    (depth_dir / "img_00.png.geometric.bin").unlink()
    with caplog.at_level(logging.WARNING, logger="sdlmvs_colmap"):
        assert len(open_workspace(root).views) == 5
    assert "img_00.png" in caplog.text
    for p in depth_dir.glob("*"):
        p.rename(p.with_name(p.name.replace("geometric", "photometric")))
    assert open_workspace(root).depth_type == "photometric"
    for p in depth_dir.glob("*"):
        p.unlink()
    with pytest.raises(SdlmvsError, match="no photometric depth maps"):
        open_workspace(root)


def test_bad_inputs(tmp_path, ws):
    with pytest.raises(SdlmvsError, match="not a dense workspace"):
        open_workspace(tmp_path)
    root = shutil.copytree(ws, tmp_path / "ws")
    rec = pycolmap.Reconstruction(str(root / "dense/sparse"))
    rec.camera(1).model = pycolmap.CameraModelId.SIMPLE_RADIAL
    rec.camera(1).params = [120.0, 80.0, 60.0, 0.01]
    rec.write(str(root / "dense/sparse"))
    with pytest.raises(SdlmvsError, match="PINHOLE"):
        open_workspace(root)
    (root / "georef.json").write_text("{not json")
    with pytest.raises(SdlmvsError, match="malformed georef.json"):
        open_workspace(root)


def test_no_georef_file_means_unreferenced(ws, tmp_path):
    root = shutil.copytree(ws, tmp_path / "ws")
    (root / "georef.json").unlink()
    g = open_workspace(root).georef
    assert g.crs is None and g.epsg is None and not g.offset.any()


def test_auto_depth_type_reads_photometric_maps_of_sdlmvs_workspaces_for_fusion(ws, tmp_path):
    """Our geometric maps are photometric ones already masked by fusion's own check."""
    root = shutil.copytree(ws, tmp_path / "ws")
    depth_dir = root / "dense/stereo/depth_maps"
    for p in depth_dir.glob("*.geometric.bin"):
        shutil.copy(p, p.with_name(p.name.replace("geometric", "photometric")))
    assert open_workspace(root).depth_type == "geometric"          # a COLMAP PatchMatch workspace
    (root / "dense/stereo/densify.json").write_text("{}")          # written by sdlmvs densify
    assert open_workspace(root).depth_type == "photometric"
    assert open_workspace(root, filtered=True).depth_type == "geometric"
    assert open_workspace(root, "geometric").depth_type == "geometric"
