"""Train SDL-MVS on a WHU-MVS or LuoJia-MVS folder, then evaluate it with the paper's metrics.

    python pipelines/train_eval_whu.py TRAIN_DIR TEST_DIR RUN_DIR [--format whu] [--views 3] [--steps 20000]

The training is resumable: rerun the same command after a stop and it continues from the last
checkpoint in RUN_DIR. The evaluation uses RUN_DIR's last checkpoint.
"""
import argparse
import json
from pathlib import Path

from sdlmvs_colmap.cli import setup_logging
from sdlmvs_colmap.evaluate import EvalOptions, evaluate, format_table
from sdlmvs_colmap.train import TrainOptions, train

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("train_dir", type=Path)
parser.add_argument("test_dir", type=Path)
parser.add_argument("run_dir", type=Path)
parser.add_argument("--format", choices=("whu", "luojia"), default="whu")
parser.add_argument("--views", type=int, default=3)
parser.add_argument("--steps", type=int, default=20000)
args = parser.parse_args()
setup_logging()

checkpoint = train(args.train_dir, args.run_dir, TrainOptions(views=args.views, steps=args.steps),
                   data_format=args.format)
metrics = evaluate(args.test_dir, EvalOptions(views=args.views, weights=str(checkpoint)), data_format=args.format)
print(format_table({args.run_dir.name: metrics}))
print(json.dumps(metrics, indent=2))
