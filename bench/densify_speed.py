"""densify speed and memory per image size: seconds per image and peak RSS, on CPU by default.

    nice -n 10 .venv/bin/python bench/densify_speed.py [--sizes 1600x1200 5472x3648] [--views 3]

Each size runs in its own subprocess (so peak RSS is that size's alone) on a synthetic dense
workspace: ``--images`` nadir PINHOLE views of random texture at that resolution, sparse
points on the ground. The network input is bounded by ``--max-size`` (default 1600), so a
20 MP photo costs about what a 2 MP one does. ``--weights none`` times a random-init network
with the paper's layout (PSS at every stage, 4 points: slower than the shipped ``default``).
Prints JSON.

    .venv/bin/python bench/densify_speed.py --workspace WS --max-size 800 --views 5 --zncc-weight none 10 \
        [--test-passes none 2]

times ``densify`` on copies of an existing workspace's images and model instead (a real
flight, e.g. a ``bench/end_to_end.py`` run's ``out``), once per ``--zncc-weight`` and
``--test-passes`` setting ("none": the weights' own), each in its own subprocess, back to back.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def build_workspace(root: Path, width: int, height: int, n_images: int, seed: int = 0) -> None:
    import cv2

    from sdlmvs_colmap.sfm import reconstruction_from_poses

    rng = np.random.default_rng(seed)
    focal = 0.8 * width
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    (root / "dense" / "images").mkdir(parents=True)
    cams = []
    for i in range(n_images):
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = -T[:3, :3] @ np.array([i * 10.0, 0.0, 80.0])
        name = f"img_{i:02d}.jpg"
        cams.append({"name": name, "K": K, "cam_from_world": T, "width": width, "height": height})
        small = rng.integers(0, 256, (max(1, height // 8), max(1, width // 8), 3), dtype=np.uint8)
        cv2.imwrite(str(root / "dense" / "images" / name), cv2.resize(small, (width, height)))
    pts = np.c_[rng.uniform(-60, 60 + 10 * n_images, (3000, 2)), rng.normal(0, 1.0, 3000)]
    (root / "dense" / "sparse").mkdir()
    reconstruction_from_poses(cams, pts).write(root / "dense" / "sparse")


def run_one(width: int, height: int, args) -> dict:
    from sdlmvs_colmap.densify import DensifyOptions, densify

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        build_workspace(root, width, height, args.images)
        setup = time.perf_counter() - t
        weights = None if args.weights.lower() == "none" else args.weights
        res = densify(root, DensifyOptions(views=args.views, max_size=args.max_size, weights=weights,
                                           device=args.device))
    return {"image_size": [width, height], "network_input": sorted(set(map(tuple, res.input_size.values()))),
            "views": args.views, "images": args.images, "weights": args.weights, "device": res.device,
            "seconds_per_image": res.seconds_per_image, "seconds_densify": res.seconds,
            "seconds_setup": setup,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def run_workspace(ws: Path, zncc_weight: str, test_passes: str, args) -> dict:
    import shutil

    from sdlmvs_colmap.densify import DensifyOptions, densify, find_dense_workspace

    dense = find_dense_workspace(ws)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dense"
        for sub in ("images", "sparse"):
            shutil.copytree(dense / sub, root / sub)
        weights = None if args.weights.lower() == "none" else args.weights
        res = densify(root, DensifyOptions(views=args.views, max_size=args.max_size, weights=weights, device=args.device,
                                           zncc_weight=None if zncc_weight == "none" else float(zncc_weight),
                                           test_passes=None if test_passes == "none" else int(test_passes)))
    usage = [resource.getrusage(who).ru_maxrss / 1024 for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return {"workspace": str(ws), "zncc_weight": zncc_weight, "test_passes": test_passes, "images": len(res.input_size),
            "network_input": sorted(set(map(tuple, res.input_size.values()))), "views": args.views,
            "weights": args.weights, "device": res.device, "seconds_densify": res.seconds,
            "seconds_per_image": res.seconds_per_image, "peak_rss_mb_largest_process": max(usage)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["1600x1200", "5472x3648"])
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--images", type=int, default=3)
    ap.add_argument("--max-size", type=int, default=1600)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workspace", type=Path, help="time densify on a copy of this workspace instead")
    ap.add_argument("--zncc-weight", nargs="+", default=["none"], help="with --workspace: settings to time")
    ap.add_argument("--test-passes", nargs="+", default=["none"], help="with --workspace: settings to time")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one size in this process
    ap.add_argument("--one-passes", default="none", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.workspace and args.one:
        print(json.dumps(run_workspace(args.workspace, args.one, args.one_passes, args)))
        return
    if args.one:
        w, h = map(int, args.one.split("x"))
        print(json.dumps(run_one(w, h, args)))
        return
    # each setting in its own subprocess: peak RSS is that setting's alone
    common = ["--views", str(args.views), "--images", str(args.images), "--max-size", str(args.max_size),
              "--weights", args.weights, "--device", args.device]
    if args.workspace:
        runs = [["--workspace", str(args.workspace), "--one", z, "--one-passes", n]
                for z in args.zncc_weight for n in args.test_passes]
    else:
        runs = [["--one", size] for size in args.sizes]
    results = []
    for run in runs:
        proc = subprocess.run([sys.executable, __file__, *run, *common], capture_output=True, text=True, check=True)
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(json.dumps({"benchmark": "densify_speed", "results": results}, indent=2))


if __name__ == "__main__":
    main()
