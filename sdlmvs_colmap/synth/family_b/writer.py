"""Write family-B scenes as a WHU-MVS dataset, in exactly the layout and camera-file format of
:func:`sdlmvs_colmap.synth.write_whu_dataset` (same pair.txt, same depth-range rule), so
``sdlmvs evaluate`` and ``bench/ablation.py`` read it unchanged.

Shots of one sample (5 views; 3-view readers keep 0, 1, 2):

* view 0, the reference: tilted 0 to ``ref_tilt_deg`` in a random direction;
* views 1, 2: the previous / next shot of the same strip (along image x), same attitude,
  forward overlap drawn per sample;
* views 3, 4: oblique shots (``oblique_deg``) from the neighbouring strips, looking back at
  the ground point the reference looks at, taken ``strip_time_s`` earlier / later;

flying height drawn per sample (``altitude``) with one focal length for the whole set, so
the GSD varies from sample to sample.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ... import logger
from ...atomic import write_text
from ...errors import SdlmvsError
from ...io import whu
from ..cameras import aerial_camera, ground_footprint, pinhole_K
from ..whu_writer import _depth_range, _scene_done, _scene_paths, pair_table
from .render import RenderOptions, render_view
from .scene import SceneOptions, make_scene


@dataclass
class WhuBOptions:
    """How family-B samples are shot and stored (metres, degrees, seconds)."""

    width: int = 768
    height: int = 384
    focal_px: float = 1400.0
    altitude: tuple[float, float] = (110.0, 200.0)   # above the ground under the sample
    forward_overlap: tuple[float, float] = (0.6, 0.8)
    ref_tilt_deg: float = 15.0
    oblique_deg: tuple[float, float] = (18.0, 32.0)
    attitude_jitter_deg: float = 1.5
    position_jitter: float = 1.5
    shot_time_s: float = 2.5                           # between neighbours of a strip
    strip_time_s: float = 25.0                         # between neighbouring strips
    samples_per_scene: int = 4
    depth_interval: float = 0.1
    depth_margin: float = 3.0
    scene: SceneOptions | None = None                  # None: a default scene sized for the shots
    render: RenderOptions = field(default_factory=RenderOptions)


def scene_names(scenes: int, seed: int) -> list[str]:
    """Folder names: ``b<seed>_<i>``, never equal to a family-A name (``s<seed>_<i>``)."""
    return [f"b{seed}_{i:03d}" for i in range(scenes)]


def pattern_radius(o: WhuBOptions) -> float:
    """Farthest ground distance any view of a sample sees from the reference's target point."""
    K = pinhole_K(o.focal_px, o.width, o.height)
    alt = o.altitude[1] + 40.0  # terrain under the far views may lie lower than under the centre
    tilt = o.oblique_deg[1]
    reach = alt * np.tan(np.radians(tilt))
    far = 0.0
    for pos, t, td in (((0, 0), 0.0, 0.0), ((0, reach), tilt, 180.0), ((0, -reach), tilt, 0.0)):
        T = aerial_camera([*pos, alt], 0.0, t, td)
        far = max(far, float(np.linalg.norm(ground_footprint(K, T, o.width, o.height), axis=1).max()))
    base = (1 - o.forward_overlap[0]) * o.width * alt / o.focal_px
    return far + base + alt * np.tan(np.radians(o.ref_tilt_deg)) + 3 * (
        alt * np.radians(o.attitude_jitter_deg) + o.position_jitter)


def scene_options(o: WhuBOptions) -> SceneOptions:
    return o.scene if o.scene is not None else SceneOptions(
        size=float(np.ceil(2 * (pattern_radius(o) + 20) / 10) * 10))


def sample_shots(rng: np.random.Generator, o: WhuBOptions, views: int, scene):
    """One sample's shots: list of (K, cam_from_world, time_s), the reference first."""
    K = pinhole_K(o.focal_px, o.width, o.height)
    lim = scene.half - pattern_radius(o)
    if lim <= 0:
        raise SdlmvsError(f"family-B scene of {2 * scene.half:.0f} m is too small for these shots")
    heading = rng.uniform(0, 360)
    h = np.radians(heading)
    right, forward = np.array([np.cos(h), -np.sin(h), 0]), np.array([np.sin(h), np.cos(h), 0])
    xy = rng.uniform(-lim, lim, 2)
    ground = float(scene.ground_height(*xy))
    alt = rng.uniform(*o.altitude)
    centre = np.array([*xy, ground + alt])
    tilt, tilt_dir = rng.uniform(0, o.ref_tilt_deg), rng.uniform(0, 360)
    T0 = aerial_camera(centre, heading, tilt, tilt_dir)
    axis = T0[2, :3]  # optical axis in the world
    target = centre + axis * (ground - centre[2]) / axis[2]
    base = (1 - rng.uniform(*o.forward_overlap)) * o.width * alt / o.focal_px
    shots = [(centre, tilt, tilt_dir, 0.0), (centre - base * right, tilt, tilt_dir, -o.shot_time_s),
             (centre + base * right, tilt, tilt_dir, o.shot_time_s)]
    for side, look, when in ((1, 180.0, -o.strip_time_s), (-1, 0.0, o.strip_time_s)):
        t_obl = rng.uniform(*o.oblique_deg)
        pos = np.array([*target[:2], ground + alt]) + side * alt * np.tan(np.radians(t_obl)) * forward
        shots.append((pos, t_obl, look, when))
    out = []
    for pos, t, td, when in shots[:views]:
        pos = pos + rng.normal(0, o.position_jitter, 3)
        jitter = rng.normal(0, np.radians(o.attitude_jitter_deg), 3)
        out.append((K, aerial_camera(pos, heading, t, td, jitter), when))
    return out


def write_scene(root: Path, name: str, scene_seed: int, views: int, o: WhuBOptions) -> None:
    """Render and write every sample of one family-B scene (deterministic in ``scene_seed``)."""
    scene = make_scene(scene_seed, scene_options(o))
    rng = np.random.default_rng(np.random.SeedSequence([scene_seed, 0xB1C]))
    paths = list(_scene_paths(root, name, views, o.samples_per_scene))
    for j in range(o.samples_per_scene):
        t0 = rng.uniform(0, 3600)
        for v, (K, T, when) in enumerate(sample_shots(rng, o, views, scene)):
            img_p, cam_p, dep_p = paths[j * views + v]
            view_seed = int(np.random.SeedSequence([scene_seed, j, v, 0xB]).generate_state(1)[0])
            rgb, depth = render_view(scene, K, T, o.width, o.height, o.render, view_seed, t0 + when)
            dmin, dmax = _depth_range(depth, o, o.altitude[1])
            whu.write_image(img_p, rgb)
            whu.write_depth(dep_p, depth)
            whu.write_camera(cam_p, whu.WhuCamera(K=K, cam_from_world=T, depth_min=dmin, depth_max=dmax,
                                                  depth_interval=o.depth_interval, width=o.width,
                                                  height=o.height, index=j * views + v))


def write_whu_dataset_b(out_dir: str | os.PathLike, scenes: int = 1, views: int = 5, seed: int = 0,
                        options: WhuBOptions | None = None, resume: bool = True) -> list[str]:
    """Write ``scenes`` family-B scenes in the WHU-MVS layout under ``out_dir``; returns their names.

    As :func:`sdlmvs_colmap.synth.write_whu_dataset`: complete scenes are skipped when
    ``resume``, index.txt lists every complete scene under the root, pair.txt is the same.
    """
    o = options or WhuBOptions()
    if views not in (3, 5):
        raise SdlmvsError(f"views must be 3 or 5, got {views}")
    if scenes < 1 or seed < 0:
        raise SdlmvsError(f"need scenes >= 1 and seed >= 0, got scenes={scenes} seed={seed}")
    root = Path(out_dir)
    pairs = pair_table(views)
    if (root / "pair.txt").is_file() and whu.read_pairs(root / "pair.txt") != pairs:
        raise SdlmvsError(f"{root / 'pair.txt'}: existing dataset has a different view layout")
    names = scene_names(scenes, seed)
    for i, name in enumerate(names):
        if resume and _scene_done(root, name, views, o.samples_per_scene):
            logger.info("family-B scene %s already complete, skipped", name)
            continue
        write_scene(root, name, int(np.random.SeedSequence([seed, i, 0xB5]).generate_state(1)[0]), views, o)
        logger.info("family-B scene %s written (%d/%d)", name, i + 1, len(names))
    whu.write_pairs(root / "pair.txt", pairs)
    existing = (root / "index.txt").read_text().split() if (root / "index.txt").is_file() else []
    index = [n for n in dict.fromkeys(existing + names) if (root / "Images" / n).is_dir()]
    write_text(root / "index.txt", "\n".join(index) + "\n")
    return names
