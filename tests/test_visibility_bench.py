"""bench/visibility.py: a photo sees a truth cell only when nothing stands in front of it."""
from __future__ import annotations

import numpy as np
from rasterio.transform import from_origin

from sdlmvs_colmap.workspace import DenseView

def _oblique_view(w: int = 120, h: int = 90) -> DenseView:
    """A camera 60 m up at x = -60, looking 45 deg down along +x (world z up, OpenCV axes)."""
    c, s = np.cos(np.radians(45)), np.sin(np.radians(45))
    forward = np.array([c, 0.0, -s])  # camera z
    right = np.array([0.0, -1.0, 0.0])  # camera x
    down = np.cross(forward, right)  # camera y
    R = np.stack([right, down, forward])
    C = np.array([-60.0, 0.0, 60.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ C
    K = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]])
    return DenseView("cam.jpg", K, T, w, h)


def test_a_wall_hides_the_ground_behind_it_and_depth_must_agree(bench):
    vis = bench("visibility")
    slab = bench("slab_depth")
    # 0.5 m cells over x, y in [-20, 20): flat ground at 0 with a 10 m block at x in [0, 4)
    cell = 0.5
    xs = np.arange(-20, 20, cell) + cell / 2
    height = np.zeros((xs.size, xs.size))
    height[:, (xs >= 0) & (xs < 4)] = 10.0
    transform = from_origin(-20.0, 20.0, cell, cell)
    view = _oblique_view()
    offset = np.zeros(3)
    truth = slab.dsm_raycast(view.K_at(view.width, view.height), view.cam_from_world, (view.width, view.height),
                             height, transform, offset, 10.0, 300.0).astype(np.float32)
    assert (truth > 0).mean() > 0.9
    # in front of the block, on its roof, just behind it (in its shadow from the camera), far behind
    px = np.array([-5.0, 2.0, 6.0, 18.0], np.float32)
    pz = np.array([0.0, 10.0, 0.0, 0.0], np.float32)
    py = np.zeros_like(px)
    inside, (visible, too_far, empty), beyond = vis._looks(view, [truth, truth * 1.03, np.zeros_like(truth)],
                                                           px, py, pz, 0.01)
    assert inside.all()
    # the camera at 45 deg over a 10 m block hides the 10 m of ground behind it
    assert visible.tolist() == [True, True, False, True]
    # a depth map 3 % too far agrees with nothing; an empty one neither
    assert not too_far.any()
    assert not empty.any()
    # the 3 % map lies beyond every point the photo sees; an empty map lies beyond nothing;
    # the truth is nearer than the ground the block hides, so beyond none
    assert beyond[1][visible].all()
    assert not beyond[2].any()
    assert not beyond[0].any()
