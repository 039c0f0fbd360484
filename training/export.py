"""Export a training run as shipped weights.

    .venv/bin/python training/export.py runs/default default [--step N]
    .venv/bin/python training/export.py runs/baseline baseline [--step N]

writes sdlmvs_colmap/weights/<name>.pt (model + config, no optimiser) and its sha256 in
sdlmvs_colmap/weights/weights.json. Without ``--step`` the run's last checkpoint is used;
with it, the snapshot of that step (export both runs at the same step for an equal budget).
It also copies the resumable checkpoint to training/<name>/last.pt, so a later session can
continue with ``sdlmvs train ... --init training/<name>/last.pt``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sdlmvs_colmap.atomic import write_bytes
from sdlmvs_colmap.errors import SdlmvsError
from sdlmvs_colmap.model.weights import export_weights


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("name", choices=("default", "baseline"))
    p.add_argument("--step", type=int, default=None, help="export the snapshot of this step")
    p.add_argument("--no-copy", action="store_true", help="do not copy the checkpoint into training/")
    args = p.parse_args(argv)
    last = args.run_dir / "last.pt"
    source = last if args.step is None else args.run_dir / "snapshots" / f"step_{args.step:06d}.pt"
    try:
        out = export_weights(source, args.name)
    except SdlmvsError as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    if not args.no_copy:
        dest = Path(__file__).resolve().parent / args.name
        write_bytes(dest / "last.pt", last.read_bytes())
        history = args.run_dir / "history.json"
        if history.exists():
            write_bytes(dest / "history.json", history.read_bytes())
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
