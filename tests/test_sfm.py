"""run_sfm end to end on four real drone photos (downscaled), and the CLI's user errors.

The photos are a fixture of the repository (``tests/data/brighton``: four Brighton Beach
photos at 1000 px with their EXIF and XMP), so these tests need no ``../shared``."""
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from sdlmvs_colmap.cli import main
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.sfm import SfmOptions, _matcher_for, run_sfm

BRIGHTON = Path(__file__).resolve().parent / "data" / "brighton"
PHOTOS = ["DJI_0019.JPG", "DJI_0020.JPG", "DJI_0021.JPG", "DJI_0022.JPG"]


def _small_copies(dst: Path, keep_gps=True, width=1000):
    dst.mkdir(parents=True)
    for name in PHOTOS:
        with Image.open(BRIGHTON / name) as im:
            exif = im.getexif()
            if not keep_gps:
                del exif[0x8825]
            im.resize((width, round(im.height * width / im.width)), Image.LANCZOS).save(
                dst / name, quality=92, exif=exif.tobytes())
    return dst


@pytest.fixture(scope="module")
def sfm_ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm")
    images = _small_copies(root / "photos")
    (images / "broken.jpg").write_bytes((images / PHOTOS[0]).read_bytes()[:5000])
    # one thread: pycolmap's multi-threaded mapping is not repeatable under load (the scale moved)
    res = run_sfm(images, root / "ws", SfmOptions(max_image_size=1000, max_num_features=4000, num_threads=1))
    return root, res


def test_sfm_registers_all_and_georeferences_in_utm_15n(sfm_ws):
    root, res = sfm_ws
    ws = root / "ws"
    assert res.n_registered == 4 and res.unregistered == []
    assert [n for n, _ in res.skipped] == ["broken.jpg"]
    assert res.matcher == "exhaustive" and 0 < res.mean_reprojection_error_px < 2.0
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (ws / "sparse" / f).exists()
    rec = pycolmap.Reconstruction(ws / "sparse")
    assert rec.num_cameras() == 1 and rec.camera(1).model_name == "SIMPLE_RADIAL"
    georef = json.loads((ws / "georef.json").read_text())
    assert georef["crs"] == "EPSG:32615" and georef["residual_m"] < 3.0
    assert all(isinstance(v, int) for v in georef["offset"])
    # local frame = UTM - offset: camera centres sit at the GPS position, ~40 m above ground
    from sdlmvs_colmap.georef import gps_to_utm
    from sdlmvs_colmap.images import read_gps
    for name in PHOTOS:
        c = rec.find_image_with_name(name).projection_center() + np.array(georef["offset"])
        utm = gps_to_utm([read_gps(BRIGHTON / name)], 32615)[0]
        assert np.linalg.norm(c[:2] - utm[:2]) < 3.0
        assert rec.find_image_with_name(name).viewing_direction()[2] < -0.95  # still nadir
    z_ground = np.median([p.xyz[2] for p in rec.points3D.values()])
    z_cams = np.median([rec.find_image_with_name(n).projection_center()[2] for n in PHOTOS])
    assert 25 < z_cams - z_ground < 60
    assert json.loads((ws / "sfm.json").read_text())["n_registered"] == 4


@pytest.mark.slow
def test_undistort_then_densify_with_the_network(sfm_ws):
    """The real chain on real photos: undistorted PINHOLE workspace, then the (random-init)
    network writes every COLMAP map; a rerun reuses the undistorted workspace."""
    from sdlmvs_colmap.densify import DensifyOptions, densify
    from sdlmvs_colmap.io.colmap_bin import read_array
    from sdlmvs_colmap.undistort import UndistortOptions, undistort

    ws = sfm_ws[0] / "ws"
    res = undistort(ws, UndistortOptions(max_size=400))
    assert res.n_images == 4 and max(res.image_size) <= 400 and not res.reused
    rec = pycolmap.Reconstruction(ws / "dense" / "sparse")
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    assert undistort(ws, UndistortOptions(max_size=400)).reused
    from sdlmvs_colmap.sfm import write_model
    write_model(pycolmap.Reconstruction(ws / "sparse"), ws / "sparse")  # as if sfm had run again
    assert not undistort(ws, UndistortOptions(max_size=400)).reused
    out = densify(ws, DensifyOptions(views=3, max_size=128, weights=None, device="cpu"))
    assert sorted(out.computed) == sorted(PHOTOS) and out.device == "cpu"
    for name in PHOTOS:
        d = read_array(ws / "dense" / "stereo" / "depth_maps" / f"{name}.photometric.bin")
        assert max(d.shape) == 128 and d.shape[0] % 16 == 0
        n = read_array(ws / "dense" / "stereo" / "normal_maps" / f"{name}.geometric.bin")
        assert n.shape == d.shape + (3,)


def test_no_gps_gives_a_local_levelled_frame(tmp_path):
    images = _small_copies(tmp_path / "photos", keep_gps=False, width=800)
    res = run_sfm(images, tmp_path / "ws", SfmOptions(max_image_size=800, max_num_features=3000))
    assert res.n_registered == 4
    georef = json.loads((tmp_path / "ws" / "georef.json").read_text())
    assert georef["crs"] is None and georef["frame"] == "local-levelled"
    assert georef["reason"] == "no GPS in the photos"
    rec = pycolmap.Reconstruction(tmp_path / "ws" / "sparse")
    views = np.array([im.viewing_direction() for im in rec.images.values()])
    assert np.degrees(np.arccos(-np.median(views[:, 2]))) < 5.0  # the nadir photos look down


@pytest.mark.slow
@pytest.mark.parametrize("matcher, mapper, refine", [("spatial", "incremental", False),
                                                     ("sequential", "global", True)])
def test_other_matchers_and_the_global_mapper(tmp_path, matcher, mapper, refine):
    images = _small_copies(tmp_path / "photos", width=800)
    res = run_sfm(images, tmp_path / "ws", SfmOptions(max_image_size=800, max_num_features=3000,
                                                      matcher=matcher, mapper=mapper, refine_intrinsics=refine))
    assert res.matcher == matcher and res.n_registered == 4
    assert res.georef.crs == "EPSG:32615"
    db = pycolmap.Database.open(str(tmp_path / "ws" / "database.db"))
    initial = db.read_all_cameras()[0].params  # from EXIF
    db.close()
    final = next(iter(pycolmap.Reconstruction(tmp_path / "ws" / "sparse").cameras.values())).params
    # fixed intrinsics keep the EXIF focal length and zero distortion; BA moves them otherwise
    assert np.array_equal(final, initial) != refine
    assert (res.focal_change_pct == 0) != refine
    assert json.loads((tmp_path / "ws" / "sfm.json").read_text())["focal_change_pct"] == res.focal_change_pct


def test_matcher_choice():
    o = SfmOptions()
    assert _matcher_for(o, 18, True) == "exhaustive"
    assert _matcher_for(o, 500, True) == "spatial"
    assert _matcher_for(o, 500, False) == "sequential"
    assert _matcher_for(SfmOptions(matcher="sequential"), 5, True) == "sequential"
    with pytest.raises(SdlmvsError, match="needs EXIF GPS"):
        _matcher_for(SfmOptions(matcher="spatial"), 5, False)
    with pytest.raises(SdlmvsError, match="unknown matcher"):
        _matcher_for(SfmOptions(matcher="magic"), 5, False)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["sfm", str(tmp_path / "missing"), "-o", str(tmp_path / "ws")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sdlmvs: error: image folder does not exist") and "\n" not in err
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "only.jpg")
    assert main(["sfm", str(tmp_path), "-o", str(tmp_path / "ws")]) == 2
    assert "at least 2 readable images" in capsys.readouterr().err
    assert main(["sfm", str(tmp_path), "-o", str(tmp_path / "ws"), "--camera-model", "BANANA"]) == 2
    assert "unknown COLMAP camera model" in capsys.readouterr().err


def test_fixed_intrinsics_need_an_exif_focal_length(tmp_path):
    src = _small_copies(tmp_path / "photos", keep_gps=False, width=640)
    bare = tmp_path / "bare"
    bare.mkdir()
    for p in src.iterdir():  # no EXIF at all: COLMAP guesses the focal length
        with Image.open(p) as im:
            im.save(bare / p.name, quality=92)
    with pytest.raises(SdlmvsError, match="focal length from EXIF"):
        run_sfm(bare, tmp_path / "ws", SfmOptions(max_image_size=640, max_num_features=1000,
                                                  refine_intrinsics=False))
