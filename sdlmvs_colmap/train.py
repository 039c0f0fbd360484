"""Training of SDL-MVS on WHU-MVS / LuoJia-MVS format data (paper Section IV-B).

Recipe (paper defaults): batch 1, Adam(0.9, 0.999), lr 1e-3, loss = sum_k lambda_k * mean L1
over valid pixels with lambda = 0.5 / 1 / 2 (``sigma_weight`` > 0 adds our DHD sigma term,
:func:`sigma_calibration_loss`, to each stage). Training is resumable: ``RUN_DIR/last.pt``
holds the model, optimiser, step and the network config, written atomically every
``checkpoint_every_s`` seconds and at the end; ``RUN_DIR/history.json`` holds the
validation metrics and ``RUN_DIR/snapshots/step_XXXXXX.pt`` the model every
``snapshot_every`` steps (so two runs can be exported at the same step). The last scenes
of the (first) dataset root (``val_scenes``) are held out for validation; further roots
only add training scenes.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import logger
from .atomic import atomic_path, write_json
from .errors import SdlmvsError
from .io import whu
from .model import SDLMVS, SDLMVSConfig
from .model.augment import load_texture_photos
from .model.data import DataOptions, WhuDataset
from .model.layers import cpu_has_fast_bf16
from .model.memory import reuse_freed_buffers
from .model.weights import read_checkpoint


@dataclass
class TrainOptions:
    """Training budget and data handling; defaults are the CPU recipe of docs/MODEL_CARD.md."""

    views: int = 3
    steps: int = 20000
    lr: float = 1e-3
    crop: tuple[int, int] = (256, 128)
    val_every: int = 500
    val_scenes: int = 2
    val_samples: int = 8
    val_crop: tuple[int, int] = (384, 192)
    checkpoint_every_s: float = 300.0
    snapshot_every: int = 250        # model-only RUN_DIR/snapshots/step_XXXXXX.pt, for equal-step exports
    seed: int = 0
    threads: int | None = None
    device: str = "cpu"
    init: str | None = None          # checkpoint to start from when RUN_DIR has none
    # flight-like augmentation (model/data.py): random view count, resize and COLMAP-style range
    min_views: int | None = None
    scale_range: tuple[float, float] | None = None
    colmap_range_prob: float = 0.0
    slab_range_prob: float = 0.0     # per-pixel scene-slab ranges (model/data.py)
    randomize: float = 0.0           # per-view effect probability of model/augment.py (0 = off)
    retexture: float = 0.0           # per-sample probability of a world-space retexture (model/augment.py)
    texture_photos: str | None = None  # folder of photos the retexture lays over the scene; None: procedural
    sigma_weight: float = 0.0        # weight of the DHD sigma calibration term (sigma_calibration_loss)
    # autocast: "auto" = bf16 where the hardware has it (CPU AMX/AVX-512-BF16, CUDA), else fp32;
    # "fp16" = CUDA AMP with a gradient scaler
    precision: str = "auto"
    cache_mb: float = 2000.0         # decoded training images kept in memory (model/data.py)
    workers: int = 0                 # DataLoader processes preparing items (0: in the training loop)
    time_limit_s: float | None = None  # stop and save after this many seconds (a GPU lease)


def sigma_calibration_loss(sigma: torch.Tensor, error: torch.Tensor) -> torch.Tensor:
    """mean |sigma - |error||: DHD sigma regressed onto the stage's own absolute depth error.

    sigma, error: (N,) metres over valid pixels. The error is detached, so the term shapes only
    the probability volume's spread (sigma = its standard deviation), which fusion and the DSM
    weigh points by; L1 keeps the gradient bounded where an outlier's error exceeds what the
    stage's hypothesis span can express. Its minimiser is the median |error| given the pixel.
    Our addition: the paper trains depth alone, and fine-tuning on oblique views lowered how
    well sigma ranks right and wrong pixels (docs/MODEL_CARD.md, "Session 22").
    """
    return (sigma - error.detach().abs()).abs().mean()


def cascade_loss(outputs: dict, depth_gt: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor,
                 weights: tuple[float, float, float], sigma_weight: float = 0.0
                 ) -> tuple[torch.Tensor, list[float]]:
    """sum_k lambda_k * (mean |D_k - D_gt| + sigma_weight * sigma term) over valid pixels of
    each stage (sigma term: :func:`sigma_calibration_loss`).

    depth_gt: (B, H, W) metres, valid where inside [depth_min, depth_max], (B,) or per pixel
    (B, H, W). The ground truth of a stage is its nearest-neighbour downsampling. Returns the
    loss and the per-stage L1 values.
    """
    if depth_min.dim() == 1:
        depth_min, depth_max = depth_min[:, None, None], depth_max[:, None, None]
    depth_gt = torch.where((depth_gt >= depth_min) & (depth_gt <= depth_max), depth_gt, 0)
    total = depth_gt.new_zeros(())
    per_stage = []
    for w, stage in zip(weights, outputs["stages"]):
        pred = stage["depth"]
        gt = F.interpolate(depth_gt[:, None], size=pred.shape[-2:], mode="nearest")[:, 0]
        valid = gt > 0
        if valid.any():
            error = (pred - gt)[valid]
            l1 = error.abs().mean()
            term = l1
            if sigma_weight:
                term = term + sigma_weight * sigma_calibration_loss(stage["sigma"][valid].float(), error)
        else:
            l1 = term = pred.sum() * 0
        total = total + w * term
        per_stage.append(float(l1.detach()))
    return total, per_stage


PRECISIONS = ("auto", "fp32", "bf16", "fp16")
MAX_SKIPPED = 20  # consecutive skipped updates that stop a run


def resolve_precision(precision: str, device: torch.device) -> str:
    """The autocast mode actually used: ``fp32``, ``bf16`` or ``fp16`` (see TrainOptions)."""
    if precision not in PRECISIONS:
        raise SdlmvsError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        return "bf16" if device.type == "cpu" and cpu_has_fast_bf16() else "fp32"
    if precision == "fp16" and device.type != "cuda":
        raise SdlmvsError("precision fp16 needs a CUDA device (use bf16 on the CPU)")
    return precision


def autocast(device: torch.device, precision: str):
    """Autocast context of a resolved precision (a no-op context for fp32)."""
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision, torch.float32)
    return torch.autocast(device.type, dtype=dtype, enabled=precision != "fp32")


def _same_weights(a: SDLMVSConfig, b: SDLMVSConfig) -> bool:
    """Whether ``a`` and ``b`` differ at most in the ZNCC prior, which has no weights: an
    --init checkpoint then starts a run with the prior on or off."""
    prior = {f.name: getattr(a, f.name) for f in dataclasses.fields(a) if f.name.startswith("zncc_")}
    return dataclasses.replace(b, **prior) == a


def finite_gradients(model: torch.nn.Module, loss: torch.Tensor) -> bool:
    """True when the loss and every parameter gradient are finite (after ``backward``)."""
    return bool(torch.isfinite(loss)) and all(
        bool(torch.isfinite(p.grad).all()) for p in model.parameters() if p.grad is not None)


def train_step(model: SDLMVS, optimizer, scaler, batch: dict, device: torch.device, precision: str,
               sigma_weight: float = 0.0):
    """One optimiser step on a batch; returns (loss, per-stage L1, stepped). The network runs
    under :func:`autocast`, the loss in float32 (the depths leave the network in float32).
    A non-finite loss or gradient skips the update (``stepped`` False), as fp16's GradScaler
    does: one bad sample or kernel result would otherwise turn every weight and Adam moment NaN.
    The BatchNorm statistics are put back too."""
    buffers = [b.clone() for b in model.buffers()]
    with autocast(device, precision):
        out = model(batch["images"], batch["intrinsics"], batch["cam_from_world"], batch["depth_min"],
                    batch["depth_max"])
    loss, per_stage = cascade_loss(out, batch["depth"], batch["depth_min"], batch["depth_max"],
                                   model.config.loss_weights, sigma_weight)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if precision != "fp16" and not finite_gradients(model, loss):
        optimizer.zero_grad(set_to_none=True)
        with torch.no_grad():
            for b, saved in zip(model.buffers(), buffers):
                b.copy_(saved)
        return loss, per_stage, False
    scaler.step(optimizer)
    scaler.update()
    return loss, per_stage, True


def _roots(data) -> list[Path]:
    """One dataset root or several, as a list of paths."""
    return [Path(data)] if isinstance(data, (str, os.PathLike)) else [Path(r) for r in data]


def split_samples(roots: Path | list[Path], views: int, val_scenes: int):
    """(train, validation) samples: the last ``val_scenes`` scenes of the *first* root's
    index.txt validate; every scene of the other roots trains (so adding a root keeps the
    validation set)."""
    roots = _roots(roots)
    samples = whu.list_samples(roots[0], views)
    scenes = list(dict.fromkeys(s.scene for s in samples))
    if len(scenes) <= val_scenes:
        raise SdlmvsError(f"{roots[0]}: {len(scenes)} scenes, need more than the {val_scenes} held out")
    held = set(scenes[len(scenes) - val_scenes:]) if val_scenes else set()
    train = [s for s in samples if s.scene not in held]
    for root in roots[1:]:
        train += whu.list_samples(root, views)
    return train, [s for s in samples if s.scene in held]


def _to(batch: dict, device) -> dict:
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def _batch(item: dict) -> dict:
    return {k: v[None] if torch.is_tensor(v) else [v] for k, v in item.items()}


@torch.no_grad()
def validate(model: SDLMVS, dataset: WhuDataset, count: int, device) -> dict:
    """Mean MAE (metres, errors < 100 intervals) and <0.6 m accuracy of the final depth, in
    float32 whatever the training precision (so histories of runs compare)."""
    from .evaluate import depth_metrics

    model.eval()
    rows = []
    for i in np.linspace(0, len(dataset) - 1, min(count, len(dataset))).round().astype(int):
        b = _to(_batch(dataset[int(i)]), device)
        out = model(b["images"], b["intrinsics"], b["cam_from_world"], b["depth_min"], b["depth_max"])
        rows.append(depth_metrics(out["depth"][0].float().cpu().numpy(), b["depth"][0].cpu().numpy(),
                                  float(b["depth_min"][0]), float(b["depth_max"][0]),
                                  float(b["depth_interval"][0])))
    model.train()
    return {k: float(np.mean([r[k] for r in rows])) for k in ("mae", "acc_0.6m")}


class _StepItems(torch.utils.data.Dataset):
    """The item of training step ``s``: position ``s % n`` of a permutation seeded by the epoch
    ``s // n`` (``n = len(dataset)``), so a resumed run, or one with DataLoader workers (each
    sets the epoch of its own copy of the dataset), sees the same items in the same order."""

    def __init__(self, dataset: WhuDataset, seed: int):
        self.dataset, self.seed = dataset, seed

    def __getitem__(self, step: int) -> dict:
        epoch, pos = divmod(step, len(self.dataset))
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.dataset))
        self.dataset.set_epoch(epoch)
        return self.dataset[int(order[pos])]


def _step_items(dataset: WhuDataset, seed: int, start: int, stop: int, workers: int):
    """Iterator over the items of steps ``start..stop-1``."""
    items = _StepItems(dataset, seed)
    if not workers:
        return (items[s] for s in range(start, stop))
    loader = torch.utils.data.DataLoader(items, batch_size=None, sampler=range(start, stop),
                                         num_workers=workers, prefetch_factor=4)
    return iter(loader)


def _term_as_interrupt():
    """SIGTERM (``kill``, a batch scheduler) saves and stops like Ctrl-C; background jobs of a
    non-interactive shell ignore SIGINT, so this is the way to stop them cleanly. Returns a
    function that puts the old handler back (no-op outside the main thread)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def train(data: str | os.PathLike | list, out_dir: str | os.PathLike, options: TrainOptions | None = None,
          config: SDLMVSConfig | None = None, data_format: str = "whu") -> Path:
    """Train (or resume) a network; returns the path of the last checkpoint.

    If ``out_dir/last.pt`` exists the run continues from it with the checkpoint's config
    (a different ``config`` is an error); ``options.steps`` is the total step budget.
    """
    from tqdm import tqdm

    o = options or TrainOptions()
    if data_format not in ("whu", "luojia"):
        raise SdlmvsError(f"unknown data format {data_format!r} (use whu or luojia)")
    if o.min_views is not None and not 2 <= o.min_views <= o.views:
        raise SdlmvsError(f"min_views must lie in [2, views={o.views}], got {o.min_views}")
    if o.threads:
        torch.set_num_threads(o.threads)
    out_dir = Path(out_dir)
    roots = _roots(data)
    device = torch.device(o.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SdlmvsError("--device cuda requested but CUDA is not available")
    if device.type == "cpu":
        reuse_freed_buffers()
    precision = resolve_precision(o.precision, device)
    last = out_dir / "last.pt"
    start = last if last.exists() else (Path(o.init) if o.init else None)
    ckpt = read_checkpoint(start) if start else None
    if ckpt is not None:
        ckpt_config = SDLMVSConfig.from_dict(ckpt["config"])
        if config is not None and config != ckpt_config and not (start != last and _same_weights(config, ckpt_config)):
            raise SdlmvsError(f"{start}: checkpoint config differs from the requested one; "
                              f"use a new --out folder or the same options")
        config = config if config is not None and start != last else ckpt_config
    config = config or SDLMVSConfig()

    torch.manual_seed(config.seed)
    model = SDLMVS(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=o.lr, betas=(0.9, 0.999))
    scaler = torch.amp.GradScaler(device.type, enabled=precision == "fp16")
    step, history = 0, []
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
            for group in optimizer.param_groups:  # this run's lr applies (a resume can lower it)
                if group["lr"] != o.lr:
                    logger.info("learning rate %g -> %g", group["lr"], o.lr)
                group["lr"] = o.lr
            step = int(ckpt["step"])
            history = list(ckpt.get("history", []))
        logger.info("resuming from %s at step %d", start, step)

    train_samples, val_samples = split_samples(roots, o.views, o.val_scenes)
    train_set = WhuDataset(roots[0], DataOptions(
        o.views, tuple(o.crop), True, True, o.seed, min_views=o.min_views,
        scale_range=tuple(o.scale_range) if o.scale_range else None,
        colmap_range_prob=o.colmap_range_prob, randomize=o.randomize, slab_range_prob=o.slab_range_prob,
        retexture=o.retexture, cache_mb=o.cache_mb,
        texture_photos=load_texture_photos(o.texture_photos) if o.texture_photos and o.retexture > 0 else ()),
        train_samples)
    # validation stays at the WHU setting (fewest views, camera-file ranges) so runs compare
    val_set = WhuDataset(roots[0], DataOptions(o.min_views or o.views, tuple(o.val_crop), False, False, o.seed),
                         val_samples) if val_samples else None
    logger.info("training on %d samples (%d held out), %s views, crop %s, device %s, %s, randomize %g, "
                "retexture %g%s",
                len(train_set), len(val_samples),
                f"{o.min_views}-{o.views}" if o.min_views else o.views, o.crop, device, precision, o.randomize,
                o.retexture, f" ({len(train_set.options.texture_photos)} photos)" if train_set.options.texture_photos else "")

    def save():
        payload = {"config": config.to_dict(), "model": model.state_dict(),
                   "optimizer": optimizer.state_dict(), "step": step, "history": history,
                   "train": {**dataclasses.asdict(o), "data": [str(r) for r in roots], "format": data_format}}
        with atomic_path(last) as tmp:
            torch.save(payload, tmp)
        write_json(out_dir / "history.json", history)

    model.train()
    skipped = 0
    started = last_save = time.monotonic()
    items = _step_items(train_set, o.seed, step, o.steps, o.workers)
    bar = tqdm(total=o.steps, initial=step, desc=out_dir.name, unit="step", dynamic_ncols=True)
    restore = _term_as_interrupt()
    try:
        while step < o.steps:
            b = _to(_batch(next(items)), device)
            loss, per_stage, stepped = train_step(model, optimizer, scaler, b, device, precision, o.sigma_weight)
            step += 1
            skipped = 0 if stepped else skipped + 1
            if skipped:
                logger.warning("step %d: non-finite loss or gradient, update skipped", step)
            if skipped >= MAX_SKIPPED:
                save()
                raise SdlmvsError(f"{MAX_SKIPPED} steps in a row had a non-finite loss or gradient "
                                  f"(step {step}); try --precision fp32")
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}", l1=f"{per_stage[-1]:.3f}")
            if val_set is not None and (step % o.val_every == 0 or step == o.steps):
                metrics = validate(model, val_set, o.val_samples, device)
                history.append({"step": step, **metrics, "loss": loss.item()})
                logger.info("step %d: val MAE %.3f m, <0.6 m %.3f", step, metrics["mae"], metrics["acc_0.6m"])
            if o.snapshot_every and step % o.snapshot_every == 0:
                with atomic_path(out_dir / "snapshots" / f"step_{step:06d}.pt") as tmp:
                    torch.save({"config": config.to_dict(), "model": model.state_dict(), "step": step}, tmp)
            if time.monotonic() - last_save > o.checkpoint_every_s or step == o.steps:
                save()
                last_save = time.monotonic()
            if o.time_limit_s is not None and time.monotonic() - started > o.time_limit_s:
                save()
                logger.info("time limit of %.0f s reached at step %d; checkpoint saved", o.time_limit_s, step)
                break
    except KeyboardInterrupt:
        save()  # Ctrl-C keeps every finished step: the rerun resumes here
        logger.info("interrupted at step %d; checkpoint saved to %s", step, last)
        raise
    finally:
        restore()
    bar.close()
    if not last.exists():
        save()
    return last

