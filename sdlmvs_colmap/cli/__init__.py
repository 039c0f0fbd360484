"""``sdlmvs`` command line: a thin layer over the stage functions.

Every verb lives in its own module in this package and exposes ``register(subparsers)``,
which adds an ``argparse`` sub-parser with ``set_defaults(func=run)``; ``run(args)`` returns
an exit code. Verbs are discovered, so adding one means adding one module. Heavy imports
(torch, open3d, pycolmap) belong inside ``run`` so ``sdlmvs --help`` stays instant.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys

from .. import __version__, logger
from ..errors import SdlmvsError


def _verb_modules():
    mods = []
    for info in pkgutil.iter_modules(__path__):
        if not info.name.startswith("_"):
            mods.append(importlib.import_module(f"{__name__}.{info.name}"))
    return sorted(mods, key=lambda m: (getattr(m, "ORDER", 50), m.__name__))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sdlmvs",
        description="SDL-MVS deep multi-view stereo for COLMAP: drone photos to point cloud, mesh and DSM.")
    parser.add_argument("--version", action="version", version=f"sdlmvs-colmap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for mod in _verb_modules():
        mod.register(sub)
    return parser


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time, so a handler outlives a swapped stream."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass


def setup_logging(debug: bool = False, quiet: bool = False) -> None:
    level = logging.DEBUG if debug else logging.WARNING if quiet else logging.INFO
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(message)s", "%H:%M:%S"))
    handler.setLevel(level)
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    setup_logging(args.debug, args.quiet)
    # COLMAP's own INFO log (glog) would drown ours; it reads this before pycolmap's first import.
    os.environ.setdefault("GLOG_minloglevel", "0" if args.debug else "1")
    try:
        return int(args.func(args) or 0)
    except SdlmvsError as e:
        if args.debug:
            raise
        print(f"sdlmvs: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("sdlmvs: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug or an unexpected environment: still one line unless --debug
        if args.debug:
            raise
        print(f"sdlmvs: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
