"""Family-B WHU crops with one of its differences from family A switched off at a time: which
one costs the network most, measured against the ZNCC floor on the same crops.

    nice -n 5 .venv/bin/python bench/family_b_effects.py [--root data/whu_b_effects] [--views 3]
        [--limit 16] [--weights default] [--variants as_is no_shadows ...] [--threads 2]

Every variant is the held-out test set of ``bench/ablation.py`` (its seed, 4 scenes of 4
samples, 768 x 384) written with one change. The radiometric ones render the same scenes from
the same cameras; the geometric ones change a scene or camera option, which redraws the rest of
each scene too, so small differences between them are noise:

* ``no_shadows`` / ``no_clouds`` / ``no_specular`` / ``no_camera``: the renderer's sun
  shadows, drifting cloud shadows, specular roofs, or camera effects (per-photo gain and white
  balance, blur, noise, JPEG) off (``RenderOptions``);
* ``procedural``: procedural albedo instead of crops of real drone photos (``photo_dir=None``);
* ``radiometry_off``: all of the above at once, family B's geometry alone;
* ``untilted``: the reference (and so, at 3 views, its strip neighbours) shot straight down,
  not tilted up to 15 degrees; ``flat``: no regional slope and no hills; ``no_towers``: no
  25-60 m towers among the building shapes.

``as_is`` is the test set itself (``data/whu_test_b``). For each: the network's MAE, <0.6 m and
MAE where some source sees the pixel (``seen``), the floor's MAE, and their ratio. A variant
whose ratio falls far below ``as_is``'s is a difference the network copes with worse than
classical matching does, the one to train for. Prints JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS = ("as_is", "no_shadows", "no_clouds", "no_specular", "no_camera", "procedural", "radiometry_off",
            "untilted", "flat", "no_towers")


def variant_options(name: str, base=None):
    """``WhuBOptions`` of a variant: ``base`` (default: the test set's, 768 x 384, 4 samples per
    scene) with the variant's change."""
    from sdlmvs_colmap.synth.family_b import WhuBOptions
    from sdlmvs_colmap.synth.family_b.writer import scene_options

    o = base or WhuBOptions(width=768, height=384, samples_per_scene=4)
    off = {"no_shadows": {"shadows": False}, "no_clouds": {"clouds": False}, "no_specular": {"specular": False},
           "no_camera": {"camera": False},
           "radiometry_off": {"shadows": False, "clouds": False, "specular": False, "camera": False}}
    if name in off:
        o = dataclasses.replace(o, render=dataclasses.replace(o.render, **off[name]))
    if name in ("procedural", "radiometry_off"):
        o = dataclasses.replace(o, scene=dataclasses.replace(scene_options(o), photo_dir=None))
    if name == "untilted":
        o = dataclasses.replace(o, ref_tilt_deg=0.0)
    if name == "flat":
        o = dataclasses.replace(o, scene=dataclasses.replace(scene_options(o), slope=(0.0, 0.0), hills=(0, 0)))
    if name == "no_towers":
        shapes = list(scene_options(o).shapes)
        shapes[3] = 0.0  # hip, L, pyramid, tower, shed
        o = dataclasses.replace(o, scene=dataclasses.replace(scene_options(o), shapes=tuple(shapes)))
    return o


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("data/whu_b_effects"))
    ap.add_argument("--test-root-b", type=Path, default=Path("data/whu_test_b"), help="the as_is test set")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--limit", type=int, default=16)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()

    import torch
    from ablation import TEST_SEED_B, ensure_test_set
    from classical_floor import evaluate_floor

    from sdlmvs_colmap.evaluate import EvalOptions, evaluate
    from sdlmvs_colmap.synth.family_b import write_whu_dataset_b

    torch.set_num_threads(a.threads)  # the floor runs outside evaluate()
    rows = {}
    for name in a.variants:
        if name == "as_is":
            root = a.test_root_b
            ensure_test_set("B", root, 4, 4, (768, 384))
        else:
            root = a.root / name
            write_whu_dataset_b(root, scenes=4, views=5, seed=TEST_SEED_B, options=variant_options(name))
        net = evaluate(root, EvalOptions(views=a.views, weights=a.weights, limit=a.limit, threads=a.threads))
        floor = evaluate_floor(root, (a.views,), a.limit)[a.views]
        rows[name] = {"root": str(root), "mae": net["mae"], "acc_0.6m": net["acc_0.6m"],
                      "seen_mae": net["seen"]["mae"], "floor_mae": floor["mae"],
                      "mae_over_floor": net["mae"] / floor["mae"]}
        print(f"{name}: {json.dumps(rows[name])}", file=sys.stderr, flush=True)
    print(json.dumps({"views": a.views, "limit": a.limit, "weights": a.weights, "test_seed": TEST_SEED_B,
                      "variants": rows}, indent=1))


if __name__ == "__main__":
    main()
