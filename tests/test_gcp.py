"""ODM gcp_list.txt reader: the three CRS forms, geographic input, errors that name the line."""
import numpy as np
import pytest

from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.gcp import parse_crs, read_gcp_file

LINES = """\
576705.120 5188171.300 180.250 1024.5 768.0 DJI_0018.JPG gcp_a
576705.120 5188171.300 180.250 2001.0 1500.5 DJI_0019.JPG gcp_a
576755.000 5188201.000 182.000 300 400 DJI_0019.JPG gcp_b
576725.5\t5188251.0\t181.5\t10\t20\tDJI_0020.JPG
"""


@pytest.mark.parametrize("header", ["EPSG:32615", "+proj=utm +zone=15 +datum=WGS84 +units=m +no_defs",
                                    "WGS84 UTM 15N"])
def test_three_crs_forms_read_the_same(tmp_path, header):
    f = tmp_path / "gcp_list.txt"
    f.write_text(header + "\n" + LINES)
    gcps = read_gcp_file(f)
    assert gcps.crs == "EPSG:32615"
    assert gcps.names() == ["gcp_a", "gcp_b", "576725.500_5188251.000_181.500"]  # unnamed: by coordinates
    a = gcps.points[0]
    np.testing.assert_allclose(a.xyz, [576705.12, 5188171.3, 180.25])
    assert a.observations == [("DJI_0018.JPG", 1024.5, 768.0), ("DJI_0019.JPG", 2001.0, 1500.5)]


def test_southern_and_non_utm_crs():
    assert parse_crs("WGS84 UTM 56S") == "EPSG:32756"
    assert parse_crs("epsg:2056") == "EPSG:2056"  # Swiss LV95, metres
    with pytest.raises(SdlmvsError, match="zone 61"):
        parse_crs("WGS84 UTM 61N")


def test_geographic_gcps_move_to_their_utm_zone(tmp_path):
    f = tmp_path / "gcp_list.txt"
    f.write_text("EPSG:4326\n-91.994 46.8426 180.0 100 200 a.jpg p1\n-91.993 46.8427 181.0 150 250 a.jpg p2\n")
    gcps = read_gcp_file(f)
    assert gcps.crs == "EPSG:32615"
    assert 576000 < gcps.points[0].xyz[0] < 577500 and 5187000 < gcps.points[0].xyz[1] < 5189000
    assert gcps.points[0].xyz[2] == 180.0


@pytest.mark.parametrize("body, message", [
    ("", "empty GCP file"),
    ("not a crs at all\n1 2 3 4 5 a.jpg\n", ":1: cannot read the CRS line"),
    ("EPSG:32615\n1 2 3 4 5\n", ":2: expected 'geo_x geo_y geo_z image_x image_y image_name"),
    ("EPSG:32615\n1 2 3 4 5 a.jpg\n1 2 x 4 5 b.jpg\n", ":3: the first five fields must be numbers"),
    ("EPSG:32615\n1 2 3 -4 5 a.jpg\n", ":2: coordinates must be finite and pixel coordinates non-negative"),
    ("EPSG:32615\n1 2 3 4 5 a.jpg p\n1 2 9 4 5 b.jpg p\n", ":3: GCP 'p' has other coordinates"),
    ("EPSG:32615\n# only a comment\n", "no GCP lines"),
])
def test_bad_files_name_their_line(tmp_path, body, message):
    f = tmp_path / "gcp_list.txt"
    f.write_text(body)
    with pytest.raises(SdlmvsError, match=message.replace("(", r"\(").replace("[", r"\[")) as e:
        read_gcp_file(f)
    assert "\n" not in str(e.value)
    if ":" in message[:3]:
        assert str(f) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(SdlmvsError, match="GCP file not found"):
        read_gcp_file(tmp_path / "nope.txt")
