"""``sdlmvs train --data DIR --out RUN_DIR``: train SDL-MVS (resumes from RUN_DIR/last.pt)."""
from __future__ import annotations

from pathlib import Path

ORDER = 80


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def _pair(text: str) -> tuple[float, float]:
    lo, _, hi = text.partition(",")
    return float(lo), float(hi)


def _stages(text: str) -> tuple[int, ...]:
    return tuple(int(k) for k in text.split(",") if k.strip())


def register(subparsers) -> None:
    # Option defaults are left to TrainOptions (None here), so --help does not import torch.
    p = subparsers.add_parser("train", help="train the SDL-MVS network on WHU/LuoJia-format data",
                              description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="WHU-MVS or LuoJia-MVS root(s); validation comes from the first")
    p.add_argument("--format", choices=("whu", "luojia"), default="whu")
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoint, history)")
    p.add_argument("--views", type=int, default=None)
    p.add_argument("--pss", choices=("both", "3d", "2d", "off"), default="both")
    p.add_argument("--pss-stages", type=_stages, default=(1, 2, 3), metavar="1,2,3",
                   help="cascade stages that run PSS (the others warp plainly)")
    p.add_argument("--pss-points", type=int, default=4, help="2D sampling points per frustum point")
    p.add_argument("--dhd-range", choices=("on", "off"), default="on", help="deformable (on) or fixed range")
    p.add_argument("--interval", choices=("clid", "sid", "uniform"), default="clid")
    p.add_argument("--visibility", choices=("on", "off"), default="off",
                   help="cost over the views that see each point (SDLMVSConfig.visibility)")
    p.add_argument("--cost", choices=("variance", "gwc"), default="variance",
                   help="cost volume: variance over the views (paper) or group-wise correlation")
    p.add_argument("--cost-groups", type=_stages, default=(8, 4, 4), metavar="8,4,4",
                   help="channel groups per stage of the gwc cost")
    p.add_argument("--zncc-weight", type=float, default=0.0,
                   help="weight of the classical ZNCC prior in stages 1-2 (SDLMVSConfig.zncc_weight; 0: off)")
    p.add_argument("--steps", type=int, default=None, help="total steps (batch 1)")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--crop", type=_size, default=None, help="training crop WxH, multiples of 16")
    p.add_argument("--val-every", type=int, default=None)
    p.add_argument("--val-crop", type=_size, default=None, help="validation crop WxH")
    p.add_argument("--val-scenes", type=int, default=None, help="last scenes of index.txt held out")
    p.add_argument("--checkpoint-every", type=float, default=None, help="seconds")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default=None, help="cpu or cuda (AMP on cuda)")
    p.add_argument("--init", default=None, help="checkpoint to start from when RUN_DIR has none")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--min-views", type=int, default=None,
                   help="random view count per sample in [min-views, views] (e.g. --views 5 --min-views 3)")
    p.add_argument("--scale-range", type=_pair, default=None, metavar="LO,HI",
                   help="random resize of each sample before cropping, e.g. 0.5,1")
    p.add_argument("--colmap-range-prob", type=float, default=None,
                   help="probability of a COLMAP-style (widened sparse-percentile) depth range")
    p.add_argument("--slab-range-prob", type=float, default=None,
                   help="probability of per-pixel depth ranges from a scene slab, as densify hands them")
    p.add_argument("--randomize", type=float, default=None,
                   help="probability of each per-view radiometric/optical effect (shadows, glints, blur, "
                        "noise, JPEG, vignetting, white balance); 0 = off")
    p.add_argument("--retexture", type=float, default=None,
                   help="probability that a sample's views get a random solid texture, placed through "
                        "each view's depth map (model/augment.py retexture_views); 0 = off")
    p.add_argument("--texture-photos", default=None, metavar="DIR",
                   help="with --retexture: lay photos from DIR (.jpg/.png) over the scene instead of a procedural texture")
    p.add_argument("--sigma-loss", type=float, default=None,
                   help="weight of the term regressing each stage's DHD sigma onto its depth error (0 = off)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default=None,
                   help="autocast: auto = bf16 on CPUs with AMX/AVX-512-BF16 and on CUDA, else fp32")
    p.add_argument("--cache-mb", type=float, default=None, help="decoded training images kept in memory (MB)")
    p.add_argument("--workers", type=int, default=None, help="DataLoader processes preparing items (GPU runs)")
    p.add_argument("--time-limit", type=float, default=None, help="stop and save after this many seconds")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..model import SDLMVSConfig
    from ..train import TrainOptions, train

    config = SDLMVSConfig(pss=args.pss, pss_stages=args.pss_stages, pss_points=args.pss_points,
                          dhd_range=args.dhd_range == "on", interval=args.interval, seed=args.seed or 0,
                          visibility=args.visibility == "on", cost=args.cost, cost_groups=args.cost_groups,
                          zncc_weight=args.zncc_weight)
    given = dict(views=args.views, steps=args.steps, lr=args.lr, crop=args.crop, val_every=args.val_every,
                 val_scenes=args.val_scenes, val_crop=args.val_crop, checkpoint_every_s=args.checkpoint_every, seed=args.seed, threads=args.threads,
                 device=args.device, init=args.init, min_views=args.min_views,
                 scale_range=args.scale_range, colmap_range_prob=args.colmap_range_prob,
                 slab_range_prob=args.slab_range_prob,
                 randomize=args.randomize, retexture=args.retexture,
                 texture_photos=args.texture_photos, sigma_weight=args.sigma_loss, precision=args.precision, cache_mb=args.cache_mb,
                 workers=args.workers, time_limit_s=args.time_limit)
    options = TrainOptions(**{k: v for k, v in given.items() if v is not None})
    last = train(args.data, args.out, options, config, data_format=args.format)
    print(last)
    return 0
