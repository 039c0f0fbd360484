"""bench/dsm_accuracy.py's camera cover, which the inner footprint and dsm_breakdown's rim bands count."""
from __future__ import annotations

import numpy as np
from rasterio.transform import from_origin


def _nadir(cx: float, w: int = 40, h: int = 40, f: float = 40.0, alt: float = 50.0) -> dict:
    """A camera at (cx, 0, alt) looking straight down: it sees |x - cx|, |y| <= alt * (w - 1) / (2 f)."""
    R = np.diag([1.0, -1.0, -1.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ np.array([cx, 0.0, alt])
    K = [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]
    return {"K": K, "cam_from_world": T.tolist(), "width": w, "height": h}


def test_camera_cover_counts_the_frames_that_hold_each_cell(bench):
    acc = bench("dsm_accuracy")
    # two cameras 30 m apart, each sees 48.75 m across at 50 m: their frames overlap on x in [5.6, 24.4]
    truth = {"offset": [1000.0, 2000.0, 10.0], "images": [_nadir(0.0), _nadir(30.0)]}
    cell = 1.0
    transform = from_origin(1000.0 - 40.0, 2000.0 + 5.0, cell, cell)
    heights = np.full((10, 110), 10.0)  # ground at local z 0
    cover = acc.camera_cover(truth, transform, heights)
    x = -40.0 + (np.arange(110) + 0.5) * cell  # local x of the cell centres
    expected = (np.abs(x) <= 24.375).astype(int) + (np.abs(x - 30.0) <= 24.375).astype(int)
    np.testing.assert_array_equal(cover[5], expected)
    # a point 40 m up is inside fewer frames: each frame's ground footprint shrinks to 10 m tall
    high = acc.camera_cover(truth, transform, heights + 40.0)
    assert (high[5] <= cover[5]).all() and high[5].sum() < cover[5].sum()
    assert high[5][np.abs(x - 15.0) < 1].max() == 0  # between the cameras, out of both frames
