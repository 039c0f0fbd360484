"""``sdlmvs evaluate --data DIR --json OUT.json``: the paper's depth metrics on a WHU/LuoJia set."""
from __future__ import annotations

from pathlib import Path

from .densify import scales_arg

ORDER = 81


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="MAE, <0.6 m, <3-interval, completeness of SDL-MVS depth",
                              description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="WHU-MVS or LuoJia-MVS root")
    p.add_argument("--format", choices=("whu", "luojia"), default="whu")
    p.add_argument("--views", type=int, choices=(3, 5), default=3)
    p.add_argument("--weights", default="default", help="default, baseline or a weights/checkpoint file")
    p.add_argument("--json", type=Path, required=True, help="output metrics JSON")
    p.add_argument("--limit", type=int, default=0, help="evaluate N samples spread over the set")
    p.add_argument("--device", default="cpu", help="cpu or cuda (AMP on cuda)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--test-passes", type=int, choices=(1, 2, 3, 4), default=None, metavar="N",
                   help="network passes per sample, the views as shot and flipped (`sdlmvs densify --help`; "
                        "default: the weights' own, 1)")
    p.add_argument("--test-scales", type=scales_arg, default=None, metavar="S,S,...",
                   help="each pass also with the views resized by these factors (`sdlmvs densify --help`; default: "
                        "the weights' own, 1)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..atomic import write_json
    from ..evaluate import EvalOptions, evaluate, format_table

    result = evaluate(args.data, EvalOptions(views=args.views, weights=args.weights, limit=args.limit,
                                             device=args.device, threads=args.threads,
                                             test_passes=args.test_passes, test_scales=args.test_scales),
                      data_format=args.format)
    write_json(args.json, result)
    print(format_table({str(args.weights): result}))
    return 0
