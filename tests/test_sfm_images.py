"""Image discovery and validation: odd files, odd pixel formats, EXIF GPS, user errors."""
import numpy as np
import pytest
from PIL import Image

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.images import GpsFix, discover_images, prepare_images, read_gps


def _texture(h=64, w=96, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _gps_exif(lat, lon, alt):
    ex = Image.Exif()
    def dms(x):
        x = abs(x)
        d, m = int(x), int((x - int(x)) * 60)
        return (float(d), float(m), round((x - d - m / 60) * 3600, 4))
    ex[0x010F], ex[0x0110] = "ACME", "Cam 1"
    gps = ex.get_ifd(0x8825)
    gps.update({1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon),
                5: b"\x00", 6: float(alt)})
    return ex


def test_discovery_is_case_insensitive_and_sorted(tmp_path):
    for name in ("b.JPG", "a.jpeg", "c.Png", "d.TIF", "e.tiff", "notes.txt", ".hidden.jpg"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    assert [p.name for p in discover_images(tmp_path)] == ["a.jpeg", "b.JPG", "c.Png", "d.TIF", "e.tiff"]


def test_odd_formats_are_normalised_and_corrupt_files_skipped(tmp_path):
    src, out = tmp_path / "in", tmp_path / "ws" / "images"
    src.mkdir()
    Image.fromarray(_texture()).save(src / "rgb.jpg", exif=_gps_exif(46.84, -91.99, 198.3))
    Image.fromarray(_texture(seed=1)[..., 0]).save(src / "gray.png")
    Image.fromarray(_texture(seed=2)[..., 0].astype(np.uint16) * 200).save(src / "deep16.tif")
    rgba = np.dstack([_texture(seed=3), np.full((64, 96), 255, np.uint8)])
    rgba[:10, :, 3] = 0
    Image.fromarray(rgba, "RGBA").save(src / "alpha.png")
    Image.fromarray(_texture(seed=4)).save(src / "ünïcødé 写真.jpg")
    good = (src / "rgb.jpg").read_bytes()
    (src / "truncated.jpg").write_bytes(good[: len(good) // 2])
    (src / "garbage.tif").write_bytes(b"not an image at all")
    before = {p.name: p.read_bytes() for p in src.iterdir()}

    imset = prepare_images(src, out)

    names = {im.name: im for im in imset.images}
    assert set(names) == {"rgb.jpg", "gray.png", "deep16.tif", "alpha.png", "ünïcødé 写真.jpg"}
    assert {n for n, _ in imset.skipped} == {"truncated.jpg", "garbage.tif"}
    for name, im in names.items():
        with Image.open(out / name) as img:
            assert img.mode == "RGB" and img.size == (96, 64)
    assert names["gray.png"].normalised and names["deep16.tif"].normalised and names["alpha.png"].normalised
    assert not names["rgb.jpg"].normalised and (out / "rgb.jpg").is_symlink()
    deep = np.asarray(Image.open(out / "deep16.tif"))
    assert deep.max() == 255 and deep.min() == 0  # the 16-bit range is stretched, not clipped
    alpha = np.asarray(Image.open(out / "alpha.png"))
    assert (alpha[:10] == 0).all()  # transparent pixels on black
    # GPS read, make/model grouping key, input folder untouched
    gps = names["rgb.jpg"].gps
    assert gps.lat == pytest.approx(46.84, abs=1e-5) and gps.lon == pytest.approx(-91.99, abs=1e-5)
    assert gps.alt == pytest.approx(198.3)
    assert names["rgb.jpg"].camera_key == ("ACME", "Cam 1", 96, 64)
    assert imset.gps() == {"rgb.jpg": gps}
    assert {p.name: p.read_bytes() for p in src.iterdir()} == before


def test_real_dji_gps():
    from test_sfm import BRIGHTON

    fix = read_gps(sorted(BRIGHTON.glob("*.JPG"))[0])
    assert isinstance(fix, GpsFix)
    assert fix.lat == pytest.approx(46.843, abs=0.002) and fix.lon == pytest.approx(-91.995, abs=0.002)
    assert fix.alt == pytest.approx(198.3, abs=1.0)


@pytest.mark.parametrize("case, message", [
    ("missing", "does not exist"),
    ("empty", "no images"),
    ("no_images", "no images"),
    ("one", "at least 2 readable images, found 1"),
    ("all_corrupt", "found 0 in .* \\(2 unreadable\\)"),
])
def test_user_errors_are_one_clear_line(tmp_path, case, message):
    src = tmp_path / "in"
    if case != "missing":
        src.mkdir()
    if case == "no_images":
        (src / "readme.txt").write_text("hi")
    if case == "one":
        Image.fromarray(_texture()).save(src / "a.jpg")
    if case == "all_corrupt":
        (src / "a.jpg").write_bytes(b"x")
        (src / "b.jpg").write_bytes(b"y")
    with pytest.raises(SdlmvsError, match=message) as e:
        prepare_images(src, tmp_path / "ws" / "images")
    assert "\n" not in str(e.value)


def test_workspace_images_must_not_be_the_input(tmp_path):
    for i in range(2):
        Image.fromarray(_texture(seed=i)).save(tmp_path / f"{i}.jpg")
    with pytest.raises(SdlmvsError, match="must not be the input"):
        prepare_images(tmp_path, tmp_path)
