"""``sdlmvs adapt WS -o WEIGHTS.pt``: fine-tune SDL-MVS on the workspace's own photos (self-supervised)."""
from __future__ import annotations

from pathlib import Path

ORDER = 28


def register(subparsers) -> None:
    from ..adapt import AdaptOptions

    d = AdaptOptions()
    p = subparsers.add_parser("adapt", help="self-supervised fine-tuning on a dense workspace (no ground truth)",
                              description=__doc__.splitlines()[0])
    p.add_argument("ws", type=Path, help="workspace (WS/dense is used when present) or a COLMAP dense folder")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="weights file to write (adapt.json goes beside it); use with densify --weights")
    p.add_argument("--minutes", type=float, default=d.minutes, help="training budget (wall clock)")
    p.add_argument("--weights", default=d.weights, help="weights to start from: default, baseline or a file")
    p.add_argument("--views", type=int, default=d.views, help="views per sample, reference included")
    p.add_argument("--max-size", type=int, default=d.max_size,
                   help="long side the images are resized to (use densify's --max-size)")
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    p.add_argument("--pseudo-weight", type=float, default=d.w_pseudo,
                   help="weight of the loss against the workspace's filtered depth maps, where a densify "
                        "made them (0: photometric, consistency and tie-point losses only)")
    p.add_argument("--photometric-weight", type=float, default=d.w_photometric,
                   help="weight of the loss of sources warped into the reference with the predicted depth")
    p.add_argument("--photometric", choices=("ssim_l1", "zncc"), default=d.photometric,
                   help="photometric matching error: SSIM + L1, or 7 x 7 ZNCC (blind to shadows' interiors)")
    p.add_argument("--photometric-max-ratio", type=float, default=d.photometric_max_ratio,
                   help="leave a source out where its local brightness departs from the reference's by more "
                        "than this factor beyond their usual ratio (shadows, highlights; default: off)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default=d.device, help="auto, cpu or cuda")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=d.precision,
                   help="autocast: auto = bf16 on CPUs with AMX/AVX-512-BF16 and on CUDA, else fp32")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..adapt import AdaptOptions, adapt

    adapt(args.ws, args.output, AdaptOptions(minutes=args.minutes, weights=args.weights, views=args.views,
                                             max_size=args.max_size, lr=args.lr, w_pseudo=args.pseudo_weight,
                                             w_photometric=args.photometric_weight, photometric=args.photometric,
                                             photometric_max_ratio=args.photometric_max_ratio,
                                             threads=args.threads, device=args.device, precision=args.precision))
    return 0
