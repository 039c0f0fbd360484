"""Write the synthetic training sets of the recipe (docs/MODEL_CARD.md) under DATA_DIR.

    python training/make_data.py [DATA_DIR] [--sets A B C D E F G] [--workers N] [--scenes-scale F]

* A ``whu_train``  (seed 1000): WHU-like, 150 m, GSD 0.1 m; its last 2 scenes validate.
* B ``whu_flight`` (seed 2000): flight-like, 80 m, GSD 0.12 m.
* C ``whu_fine``   (seed 3000): the GSD of real drone photos at the network's input sizes
  (0.04 m at 80 m; with the 0.5-1 resize: 0.04-0.08 m, 1600 and 800 px flights), steeper
  terrain, taller buildings, more trees.
* D ``whu_tall``   (seed 3100): 120 m, GSD 0.07 m, hilly towns (25 m relief) with tall
  buildings (up to 60 m) and dense trees: large disparities and occlusions.
* E ``whu_oblique`` (seed 3200): stage 5, nadir reference and 35° oblique sources looking
  back at it (Maltese cross, as an oblique rig shoots), 100 m, GSD 0.08 m, tall buildings
  and trees: facades, strong perspective change between views, occlusions.
* F ``whu_rig`` (seed 3300): every view, the reference too, one 30° oblique camera of a rig
  at five stations (as densify pairs a rig photo with the same camera's neighbours), 80 m,
  GSD 0.08 m: the far field, roofs against the ground behind them, facades.
* G ``whu_towers`` (seed 3400): every view of a sample tilted alike by 0-15° in a random
  direction, 100 m, GSD 0.08 m, a 5° slope under 20 m relief, 30 % of buildings 25-60 m
  towers: the large disparities, occlusions and tilted references a held-out set costs most.

Textures are the package's procedural ones only (no photo textures: those are held out).
Complete scenes on disk are skipped, so a rerun resumes. ``--scenes-scale`` multiplies the
scene counts (a GPU machine can afford more data).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

from sdlmvs_colmap.synth import TownOptions, WhuOptions, write_whu_dataset

SETS = {
    "A": ("whu_train", 24, 1000, WhuOptions(samples_per_scene=8)),
    "B": ("whu_flight", 12, 2000, WhuOptions(altitude=80.0, gsd=0.12, samples_per_scene=8)),
    "C": ("whu_fine", 12, 3000, WhuOptions(
        altitude=80.0, gsd=0.04, samples_per_scene=8,
        town=TownOptions(size=200.0, terrain_relief=12.0, building_height=(4.0, 40.0), tree_density=0.015))),
    "D": ("whu_tall", 12, 3100, WhuOptions(
        altitude=120.0, gsd=0.07, samples_per_scene=8,
        town=TownOptions(size=280.0, terrain_relief=25.0, building_height=(8.0, 60.0),
                         building_fill=0.35, tree_density=0.02))),
    "E": ("whu_oblique", 16, 3200, WhuOptions(
        altitude=100.0, gsd=0.08, samples_per_scene=8, oblique_deg=35.0,
        town=TownOptions(size=240.0, terrain_relief=15.0, building_height=(6.0, 45.0),
                         building_fill=0.3, tree_density=0.02))),
    "F": ("whu_rig", 16, 3300, WhuOptions(
        altitude=80.0, gsd=0.08, samples_per_scene=8, rig_tilt_deg=30.0,
        town=TownOptions(size=300.0, terrain_relief=15.0, building_height=(4.0, 40.0),
                         building_fill=0.3, tree_density=0.02))),
    "G": ("whu_towers", 16, 3400, WhuOptions(
        altitude=100.0, gsd=0.08, samples_per_scene=8, tilt_max_deg=15.0,
        town=TownOptions(size=300.0, terrain_relief=20.0, slope_deg=5.0, building_height=(4.0, 30.0),
                         building_fill=0.3, tower_fraction=0.3, tree_density=0.015))),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir", nargs="?", default="data")
    ap.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--scenes-scale", type=float, default=1.0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for key in args.sets:
        name, scenes, seed, options = SETS[key]
        # A's scene list fixes the validation split: never scale it
        n = scenes if key == "A" else max(1, round(scenes * args.scenes_scale))
        write_whu_dataset(os.path.join(args.data_dir, name), scenes=n, views=5, seed=seed,
                          options=options, workers=args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
