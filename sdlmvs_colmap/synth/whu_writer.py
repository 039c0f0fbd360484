"""Write synthetic towns as a WHU-MVS (or LuoJia-MVS) dataset with ground-truth depth.

Each scene is one town; each sample is a group of ``views`` neighbouring aerial shots
around a random point of the town, like crops of overlapping photos of a block flight:

* view 0: the reference, nadir, heading random per sample;
* views 1, 2: the previous / next shot of the same strip (offset along image x);
* views 3, 4: the neighbouring strips (offset along image y);

each with small attitude and position jitter. With ``oblique_deg`` > 0 the sources are
oblique cameras that look back at the reference footprint from that tilt (Maltese cross).
With ``rig_tilt_deg`` > 0 every view, the reference too, is the same oblique camera of a rig
at the five stations: tilted by that angle forward, right, back or left of the heading (one
of the four per sample), as a 5-camera oblique rig's photo and its densify sources are.
With ``tilt_max_deg`` > 0 every view of a sample is tilted alike by a random angle up to that,
towards a random direction (a gimbal left off nadir, a drone pitched into the wind): a tilted
reference whose scalar depth range must span its near and far edges.
View folder v of a scene holds view v of every sample; pair.txt (the same for all scenes)
lists for each view the others, nearest first in baselines, so a 3-view reader keeps the
reference's strip neighbours 1 and 2. Depth ranges per camera come from its own
ground truth, widened by a margin and snapped to the interval (0.1 m, like WHU).
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import logger
from ..atomic import write_text
from ..errors import SdlmvsError
from ..io import whu
from .cameras import aerial_camera, ground_footprint, pinhole_K
from .render import RenderOptions, render_view
from .town import TownOptions, make_town

# (right, forward) offsets of the views in units of (along-track, across-track) baseline,
# and the tilt direction (relative to the heading) that looks back at the reference.
_PATTERN = [((0, 0), 0.0), ((-1, 0), 90.0), ((1, 0), -90.0), ((0, 1), 180.0), ((0, -1), 0.0)]


@dataclass
class WhuOptions:
    """How samples are shot and stored (metres unless stated)."""

    width: int = 768
    height: int = 384
    gsd: float = 0.1                    # ground sample distance at mean ground height
    altitude: float = 150.0             # flying height above the town's mean ground
    samples_per_scene: int = 8
    forward_overlap: float = 0.65       # between views 0 and 1/2, along image x
    side_overlap: float = 0.7           # between views 0 and 3/4, along image y
    oblique_deg: float = 0.0            # > 0: sources are oblique, looking at the reference
    rig_tilt_deg: float = 0.0           # > 0: all views tilted alike (an oblique rig camera)
    tilt_max_deg: float = 0.0           # > 0: all views tilted alike by a random 0..this angle
    attitude_jitter_deg: float = 1.0
    position_jitter: float = 1.0
    depth_interval: float = 0.1
    depth_margin: float = 3.0
    layout: str = "whu"                 # "whu" (Images/<scene>/<view>/) or "luojia" (strips)
    town: TownOptions | None = None     # None: a default town sized for the samples
    render: RenderOptions = field(default_factory=RenderOptions)


def pair_table(views: int) -> dict[int, list[int]]:
    """pair.txt content for the shot pattern: each view's sources, nearest first."""
    offs = np.array([p[0] for p in _PATTERN[:views]], float)
    pairs = {}
    for v in range(views):
        d = np.linalg.norm(offs - offs[v], axis=1)
        pairs[v] = [int(i) for i in np.argsort(d, kind="stable") if i != v]
    return pairs


def scene_names(scenes: int, seed: int, layout: str = "whu") -> list[str]:
    """Folder names of the scenes; they encode the seed, so different seeds never collide."""
    prefix = "strip_" if layout == "luojia" else ""
    return [f"{prefix}s{seed}_{i:03d}" for i in range(scenes)]


def _scene_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, i, 0x3A7E]).generate_state(1)[0])


_RIG_DIRECTIONS = (0.0, 90.0, 180.0, -90.0)


def _shots(o: WhuOptions, views: int, rig_dir: float = 0.0, tilt: float | None = None):
    """Nominal shots of one sample: ((right, forward) offset in metres, tilt, tilt direction).
    ``rig_dir``: the tilt direction of every view when ``o.rig_tilt_deg`` > 0 or ``tilt`` (the
    sample's common tilt when ``o.tilt_max_deg`` > 0) is given."""
    base_x = (1 - o.forward_overlap) * o.width * o.gsd
    base_y = (1 - o.side_overlap) * o.height * o.gsd
    reach = o.altitude * np.tan(np.radians(o.oblique_deg))
    shots = []
    for v, ((sr, sf), tilt_dir) in enumerate(_PATTERN[:views]):
        if o.rig_tilt_deg or tilt is not None:
            shots.append(((sr * base_x, sf * base_y), o.rig_tilt_deg or tilt, rig_dir))
        elif o.oblique_deg and v:
            shots.append(((sr * reach, sf * reach), o.oblique_deg, tilt_dir))
        else:
            shots.append(((sr * base_x, sf * base_y), 0.0, tilt_dir))
    return shots


def pattern_radius(o: WhuOptions, views: int) -> float:
    """Distance from a sample's centre to the farthest ground point any of its views sees."""
    K = pinhole_K(o.altitude / o.gsd, o.width, o.height)
    far = 0.0
    if o.tilt_max_deg:  # the worst case: the largest tilt, in eight directions
        tilts = [(d, o.tilt_max_deg) for d in range(0, 360, 45)]
    else:
        tilts = [(d, None) for d in (_RIG_DIRECTIONS if o.rig_tilt_deg else (0.0,))]
    for rig_dir, common in tilts:
        for (dr, df), tilt, tilt_dir in _shots(o, views, rig_dir, common):
            T = aerial_camera([dr, df, o.altitude], 0.0, tilt, tilt_dir)
            far = max(far, float(np.linalg.norm(ground_footprint(K, T, o.width, o.height), axis=1).max()))
    # Attitude and position jitter move footprints by about altitude x angle (3 sigma).
    return far + 3 * (o.altitude * np.radians(o.attitude_jitter_deg) + o.position_jitter)


def town_options(o: WhuOptions, views: int) -> TownOptions:
    """The town of a scene: ``o.town``, or a default town with room for the samples."""
    if o.town is not None:
        return o.town
    return TownOptions(size=float(np.ceil(2 * (pattern_radius(o, views) + 50) / 10) * 10))


def sample_cameras(rng: np.random.Generator, options: WhuOptions, views: int, half_extent: float):
    """Cameras of one sample: list of (K, cam_from_world), view 0 first."""
    o = options
    K = pinhole_K(o.altitude / o.gsd, o.width, o.height)
    lim = half_extent - pattern_radius(o, views)
    if lim <= 0:
        raise SdlmvsError(f"town of {2 * half_extent:.0f} m is too small for these views; "
                          f"increase TownOptions.size")
    heading = rng.uniform(0, 360)
    h = np.radians(heading)
    right = np.array([np.cos(h), -np.sin(h), 0])
    forward = np.array([np.sin(h), np.cos(h), 0])
    centre = np.array([*rng.uniform(-lim, lim, 2), o.altitude])
    rig_dir, common = 0.0, None  # drawn only when on, so other sets' samples stay as they were
    if o.rig_tilt_deg:
        rig_dir = _RIG_DIRECTIONS[rng.integers(4)]
    if o.tilt_max_deg:
        common, rig_dir = rng.uniform(0, o.tilt_max_deg), rng.uniform(-180, 180)
    cams = []
    for (dr, df), tilt, tilt_dir in _shots(o, views, rig_dir, common):
        pos = centre + dr * right + df * forward + rng.normal(0, o.position_jitter, 3)
        jitter = rng.normal(0, np.radians(o.attitude_jitter_deg), 3)
        cams.append((K, aerial_camera(pos, heading, tilt, tilt_dir, jitter)))
    return cams


def _depth_range(depth: np.ndarray, o: WhuOptions, fallback: float) -> tuple[float, float]:
    valid = depth[depth > 0]
    lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (fallback * 0.5, fallback * 1.5)
    step = o.depth_interval
    k0 = max(1, int(np.floor((lo - o.depth_margin) / step)))
    k1 = int(np.ceil((hi + o.depth_margin) / step))
    return round(k0 * step, 6), round(k1 * step, 6)


def _scene_paths(root: Path, scene: str, views: int, samples: int):
    for j in range(samples):
        for v in range(views):
            yield (root / "Images" / scene / str(v) / f"{j:03d}.png",
                   root / "Cams" / scene / str(v) / f"{j:03d}.txt",
                   root / "Depths" / scene / str(v) / f"{j:03d}.png")


def write_scene(root: Path, scene: str, scene_seed: int, views: int, options: WhuOptions) -> None:
    """Render and write every sample of one scene (deterministic in ``scene_seed``)."""
    o = options
    town = make_town(scene_seed, town_options(o, views))
    rng = np.random.default_rng(np.random.SeedSequence([scene_seed, 0xCA3]))
    paths = list(_scene_paths(root, scene, views, o.samples_per_scene))
    for j in range(o.samples_per_scene):
        cams = sample_cameras(rng, o, views, town.half)
        for v, (K, T) in enumerate(cams):
            img_p, cam_p, dep_p = paths[j * views + v]
            view_seed = int(np.random.SeedSequence([scene_seed, j, v]).generate_state(1)[0])
            rgb, depth = render_view(town, K, T, o.width, o.height, o.render, view_seed)
            dmin, dmax = _depth_range(depth, o, o.altitude)
            whu.write_image(img_p, rgb)
            whu.write_depth(dep_p, depth)
            whu.write_camera(cam_p, whu.WhuCamera(K=K, cam_from_world=T, depth_min=dmin, depth_max=dmax,
                                                  depth_interval=o.depth_interval, width=o.width,
                                                  height=o.height, index=j * views + v))


def _scene_done(root: Path, scene: str, views: int, samples: int) -> bool:
    return all(p.is_file() for trio in _scene_paths(root, scene, views, samples) for p in trio)


def write_whu_dataset(out_dir: str | os.PathLike, scenes: int = 1, views: int = 5, seed: int = 0,
                      options: WhuOptions | None = None, workers: int = 1, resume: bool = True) -> list[str]:
    """Write ``scenes`` synthetic scenes in the WHU-MVS layout under ``out_dir``.

    Scenes already complete on disk are skipped when ``resume`` (every file is written
    atomically, so "all files exist" means done). Scene names encode ``seed``, and scenes of
    different seeds come from disjoint seed streams, so sets made with different seeds can
    share one root: index.txt lists every complete scene found there. Returns the names of
    this call's scenes.
    """
    o = options or WhuOptions()
    if views not in (3, 5):
        raise SdlmvsError(f"views must be 3 or 5, got {views}")
    if scenes < 1 or seed < 0:
        raise SdlmvsError(f"need scenes >= 1 and seed >= 0, got scenes={scenes} seed={seed}")
    if o.tilt_max_deg and (o.rig_tilt_deg or o.oblique_deg):
        raise SdlmvsError("tilt_max_deg cannot be combined with rig_tilt_deg or oblique_deg")
    if o.layout not in ("whu", "luojia"):
        raise SdlmvsError(f"unknown layout '{o.layout}' (use whu or luojia)")
    if o.altitude * 64 >= 65535 * 0.9:
        raise SdlmvsError(f"altitude {o.altitude} m is beyond the uint16 depth range (1023 m)")
    root = Path(out_dir)
    pairs = pair_table(views)
    if (root / "pair.txt").is_file() and whu.read_pairs(root / "pair.txt") != pairs:
        raise SdlmvsError(f"{root / 'pair.txt'}: existing dataset has a different view layout")
    names = scene_names(scenes, seed, o.layout)
    todo = [(i, n) for i, n in enumerate(names)
            if not (resume and _scene_done(root, n, views, o.samples_per_scene))]
    if len(todo) < len(names):
        logger.info("%d of %d scenes already complete, skipped", len(names) - len(todo), len(names))
    jobs = [(root, n, _scene_seed(seed, i), views, o) for i, n in todo]
    if workers > 1 and len(jobs) > 1:
        # spawn: forking a process that holds Open3D's thread pool can deadlock.
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
            futures = [ex.submit(write_scene, *job) for job in jobs]
            for k, fut in enumerate(cf.as_completed(futures), 1):
                fut.result()
                logger.info("scene %d/%d written", k, len(jobs))
    else:
        for k, job in enumerate(jobs, 1):
            write_scene(*job)
            logger.info("scene %s written (%d/%d)", job[1], k, len(jobs))
    whu.write_pairs(root / "pair.txt", pairs)
    existing = (root / "index.txt").read_text().split() if (root / "index.txt").is_file() else []
    index = list(dict.fromkeys(existing + names))
    index = [n for n in index if (root / "Images" / n).is_dir()]
    write_text(root / "index.txt", "\n".join(index) + "\n")
    return names


def reprojection_disagreement(sample: whu.WhuSample) -> np.ndarray:
    """Relative depth disagreement of a sample's ground truth across its views, (P,).

    Every valid reference pixel is back-projected with its depth and projected into each
    source; the value is |z in the source - source depth at the nearest pixel| / source depth.
    Occluded pixels (the source sees something nearer) give large values; the median is the
    consistency of the cameras and depths.
    """
    from ..geometry import backproject, project

    ref_cam = whu.read_camera(sample.cams[0])
    ref_depth = whu.read_depth(sample.depths[0]).astype(np.float64)
    pts = backproject(ref_depth, ref_cam.K, ref_cam.cam_from_world)
    out = []
    for cam_p, dep_p in zip(sample.cams[1:], sample.depths[1:]):
        cam, depth = whu.read_camera(cam_p), whu.read_depth(dep_p)
        u, v, z = project(pts, cam.K, cam.cam_from_world)
        ui, vi = np.rint(u), np.rint(v)
        ok = (ref_depth > 0) & (ui >= 0) & (vi >= 0) & (ui < cam.width) & (vi < cam.height)
        d = depth[vi[ok].astype(int), ui[ok].astype(int)]
        good = d > 0
        out.append(np.abs(z[ok][good] - d[good]) / d[good])
    return np.concatenate(out) if out else np.zeros(0)
