"""Synthetic family B: a held-out test family that no shipped network is trained on.

Family A (``synth.town``, ``texture``, ``render``, ``whu_writer``) made every training set,
and a network can learn its statistics rather than stereo (issue 12). Family B shares the
output format and the geometry conventions (pixel-centre ``K``, OpenCV ``cam_from_world``,
depth = camera z, Open3D ray casting), and as little else as possible:

============  =====================================  ==========================================
              family A                               family B
============  =====================================  ==========================================
textures      two 1/f Gaussian noise tiles,          crops of real drone photos (Brighton
              per-class flat colours                 Beach, BSD-2: grass, asphalt, canopy)
                                                     plus cellular gravel, value-noise soil,
                                                     brick, metal seams, glass panels,
                                                     asphalt cracks, shingles
terrain       4 long sine waves, ~4 m relief         regional slope 3-15 % plus Gaussian hills
                                                     and hollows (up to ~25 degrees)
roads         axis-aligned grid, dashed markings     straight roads at random angles, none
buildings     axis-aligned boxes, flat / gable       rotated hip, L-shaped flat, pyramid,
                                                     mono-pitch houses and 25-60 m glass towers
trees         jittered ellipsoids in parks           conifer cones and 2-4 lobed round crowns,
                                                     in groves and along roads; parked cars
lighting      white sun, sky 0.6 + 0.4 n_z           warm low-sun colour, sky dome + ground
                                                     bounce, drifting cloud shadows (moved by
                                                     the wind between photos)
materials     Lambertian                             Blinn-Phong highlights and Fresnel sky
                                                     reflections on metal roofs, glass, cars
camera        log-normal exposure, 4 % gains,        gain 0.7-1.3, white balance 0.85-1.18,
              radial vignetting, gamma 2.2, PNG      cos^4 falloff, lens blur, Poisson-Gauss
                                                     noise, filmic + sRGB curve, JPEG 80-95
views         nadir reference, nadir strip           reference tilted up to 15 degrees, strip
              neighbours, fixed height and GSD       neighbours with the same tilt, oblique
                                                     (18-32 degrees) cross-strip views 25 s
                                                     apart, flying height (so GSD) per sample
============  =====================================  ==========================================

Why: each row is a statistic a network can shortcut on (texture spectrum, ground colour
at a given depth, axis-aligned edges, brightness constancy between views, nadir geometry).
A held-out family that changes all of them at once measures stereo matching, not recall of
the generator; the ZNCC plane sweep of ``bench/classical_floor.py`` is its yardstick.

The photo textures read ``SceneOptions.photo_dir`` (default:
``shared/data/brighton_beach/images`` beside the repository); ``photo_dir=None`` replaces
them by procedural stand-ins. Everything is deterministic in the seeds.
"""
from .render import RenderOptions, render_view
from .scene import Scene, SceneOptions, make_scene
from .writer import WhuBOptions, write_whu_dataset_b

__all__ = ["RenderOptions", "Scene", "SceneOptions", "WhuBOptions", "make_scene", "render_view",
           "write_whu_dataset_b"]
