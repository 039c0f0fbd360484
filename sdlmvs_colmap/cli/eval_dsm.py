"""``sdlmvs eval-dsm PRED.tif GT.tif --json OUT``: DSM accuracy on the ground truth's grid."""
from __future__ import annotations

from pathlib import Path

ORDER = 46


def register(subparsers) -> None:
    from ..eval_dsm import EvalOptions

    d = EvalOptions()
    p = subparsers.add_parser("eval-dsm", help="compare a DSM with a ground-truth DSM",
                              description=__doc__.splitlines()[0])
    p.add_argument("pred", type=Path, help="predicted DSM (GeoTIFF)")
    p.add_argument("gt", type=Path, help="ground-truth DSM (GeoTIFF); its grid is the evaluation grid")
    p.add_argument("--json", type=Path, default=None, help="write the metrics here")
    p.add_argument("--align", action="store_true",
                   help="also report metrics after a vertical bias and horizontal shift search")
    p.add_argument("--max-shift", type=float, default=d.max_shift_m, help="shift search range (m)")
    p.add_argument("--mask", type=Path, default=None, help="raster: nonzero cells are evaluated")
    p.add_argument("--buffer", type=float, default=d.buffer_m, help="shrink the evaluated region (m)")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from ..atomic import write_json
    from ..eval_dsm import EvalOptions, eval_dsm

    result = eval_dsm(args.pred, args.gt, EvalOptions(align=args.align, max_shift_m=args.max_shift,
                                                      mask=args.mask, buffer_m=args.buffer))
    if args.json:
        write_json(args.json, result)
    print(json.dumps({k: v for k, v in result.items() if k not in ("options",)}, indent=2))
    return 0
