"""Loading and exporting SDL-MVS weights.

A weights file is a ``torch.save`` dict ``{"config": SDLMVSConfig.to_dict(), "model":
state_dict, ...}``; training checkpoints add the optimiser state and step and load the same
way. Shipped weights live in ``sdlmvs_colmap/weights/<name>.pt`` and are listed with their
sha256 in ``weights/weights.json``; loading them never touches the network.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
from pathlib import Path

import torch

from ..atomic import atomic_path, write_json
from ..errors import SdlmvsError
from .config import SDLMVSConfig
from .memory import reuse_freed_buffers
from .network import SDLMVS

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
SHIPPED = ("default", "baseline")


def sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _registry(weights_dir: Path) -> dict:
    path = weights_dir / "weights.json"
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def resolve_weights(name: str | os.PathLike, weights_dir: Path = WEIGHTS_DIR) -> Path:
    """Path of shipped weights ``name`` (checksum verified) or of a user file."""
    if str(name) in SHIPPED:
        entry = _registry(weights_dir).get(str(name))
        path = weights_dir / f"{name}.pt"
        if entry is None or not path.exists():
            raise SdlmvsError(f"shipped weights {name!r} are not installed in {weights_dir} "
                              f"(export a training run with `python training/export.py`)")
        if sha256(path) != entry["sha256"]:
            raise SdlmvsError(f"{path}: sha256 mismatch with weights.json (corrupt or replaced file)")
        return path
    path = Path(name)
    if not path.is_file():
        raise SdlmvsError(f"weights file not found: {path}")
    return path


def weights_checksum(weights: str | os.PathLike | None) -> str | None:
    """sha256 of the weights ``resolve_weights`` finds; None for ``weights=None`` (random init)."""
    return None if weights is None else sha256(resolve_weights(weights))


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The dict saved in a weights file or training checkpoint (on the CPU)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise SdlmvsError(f"{path}: not a readable SDL-MVS weights file ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt or "model" not in ckpt:
        raise SdlmvsError(f"{path}: not an SDL-MVS weights file (no config/model entries)")
    return ckpt


def with_config(model: SDLMVS, **fields) -> SDLMVS:
    """``model`` with these ``SDLMVSConfig`` fields replaced: a shallow copy that shares the
    weights, so the caller's network keeps its own config; ``model`` itself if none changes."""
    if all(getattr(model.config, k) == v for k, v in fields.items()):
        return model
    out = copy.copy(model)
    out.config = dataclasses.replace(model.config, **fields)
    return out


def load_model(weights: str | os.PathLike | None = "default", device: str | torch.device = "cpu",
               config: SDLMVSConfig | None = None) -> SDLMVS:
    """An SDL-MVS network in eval mode on ``device``.

    weights: "default" (full SDL-MVS), "baseline" (PSS off, DHD off, uniform intervals), a
    path to a weights file or training checkpoint, or None for a fixed-seed random init
    (tests) of ``config`` (default config when None). On the CPU, glibc is told to keep
    freed buffers for reuse (:func:`~sdlmvs_colmap.model.memory.reuse_freed_buffers`).
    """
    if torch.device(device).type == "cpu":
        reuse_freed_buffers()
    if weights is None:
        cfg = config or SDLMVSConfig()
        with torch.random.fork_rng(devices=[]):  # leave the caller's RNG stream alone
            torch.manual_seed(cfg.seed)
            model = SDLMVS(cfg)
    else:
        path = resolve_weights(weights)
        ckpt = read_checkpoint(path)
        model = SDLMVS(SDLMVSConfig.from_dict(ckpt["config"]))
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise SdlmvsError(f"{path}: weights do not match their config ({str(e).splitlines()[0]})") from None
    return model.to(device).eval()


def export_weights(checkpoint: str | os.PathLike, name: str, weights_dir: Path = WEIGHTS_DIR) -> Path:
    """Write the model part of a training checkpoint to ``weights_dir/<name>.pt`` (fp32) and
    record its sha256 and training provenance in ``weights.json``."""
    ckpt = read_checkpoint(checkpoint)
    out = weights_dir / f"{name}.pt"
    payload = {"config": ckpt["config"], "model": ckpt["model"], "step": ckpt.get("step"),
               "train": ckpt.get("train")}
    with atomic_path(out) as tmp:
        torch.save(payload, tmp)
    registry = _registry(weights_dir)
    registry[name] = {"file": out.name, "sha256": sha256(out), "step": ckpt.get("step"),
                      "config": ckpt["config"]}
    write_json(weights_dir / "weights.json", registry)
    return out


def interpolate_weights(base: str | os.PathLike, tuned: str | os.PathLike, alpha: float) -> dict:
    """Weights ``(1 - alpha) * base + alpha * tuned`` of two networks of one config (WiSE-FT,
    Wortsman et al. 2022: a fine-tune interpolated with the weights it started from keeps
    more of the start's robustness under distribution shift). See :func:`average_weights`.
    Returns a weights dict for ``torch.save`` (config, model, and the two sources)."""
    if not 0.0 <= alpha <= 1.0:
        raise SdlmvsError(f"alpha must lie in [0, 1], got {alpha}")
    weights = average_weights([base, tuned], [1.0 - alpha, alpha])
    del weights["averaged"]
    weights["interpolated"] = {"base": str(base), "tuned": str(tuned), "alpha": float(alpha)}
    return weights


def average_weights(paths: list[str | os.PathLike], coefficients: list[float] | None = None) -> dict:
    """Weights ``sum_i c_i * w_i`` of networks of one config; ``coefficients`` default to the
    uniform mean (checkpoint averaging along one run's low-rate stretch, as in SWA). Floating
    tensors, BatchNorm statistics too, are mixed in float64; integer buffers (batch counters)
    come from the first. Returns a weights dict for ``torch.save`` (config, model, step of the
    last, and the sources)."""
    if not paths:
        raise SdlmvsError("no weights to average")
    coefficients = [1.0 / len(paths)] * len(paths) if coefficients is None else list(coefficients)
    if len(coefficients) != len(paths):
        raise SdlmvsError(f"{len(paths)} weights but {len(coefficients)} coefficients")
    ckpts = [read_checkpoint(p) for p in paths]
    first = ckpts[0]
    for path, ckpt in zip(paths[1:], ckpts[1:]):
        if SDLMVSConfig.from_dict(first["config"]) != SDLMVSConfig.from_dict(ckpt["config"]):
            raise SdlmvsError(f"{paths[0]} and {path} have different network configs")
        if first["model"].keys() != ckpt["model"].keys():
            raise SdlmvsError(f"{paths[0]} and {path} have different parameters")
    model = {}
    for k, v in first["model"].items():
        if v.is_floating_point():
            model[k] = sum(c * ckpt["model"][k].double() for c, ckpt in zip(coefficients, ckpts)).to(v.dtype)
        else:
            model[k] = v
    return {"config": first["config"], "model": model, "step": ckpts[-1].get("step"),
            "averaged": {"sources": [str(p) for p in paths], "coefficients": coefficients}}


def reduce_pss(state: dict, config: SDLMVSConfig, points: int, stages: tuple[int, ...]):
    """Weights of ``config``'s network with a cheaper PSS: the first ``points`` 2D points of
    each head (offsets and weight logits; the softmax renormalises over them) and PSS only at
    ``stages`` (the others fall back to plain warping, which has no parameters).

    Returns ``(state, new_config)``; raises :class:`SdlmvsError` when asked to add points or stages.
    """
    if points > config.pss_points or not set(stages) <= set(config.pss_stages):
        raise SdlmvsError("reduce_pss can only remove PSS points or stages")
    new = SDLMVSConfig.from_dict({**config.to_dict(), "pss_points": points, "pss_stages": stages})
    # rows of a head's last conv: [3D offset (3)] [2D offsets (P, 2)] [P point weights] [view logit]
    lo, P = (3 if config.pss in ("3d", "both") else 0), config.pss_points
    rows = torch.tensor(list(range(lo + 2 * points)) + list(range(lo + 2 * P, lo + 2 * P + points))
                        + [lo + 3 * P])
    out = {}
    for key, value in state.items():
        if key.startswith("pss."):
            if int(key.split(".")[1]) + 1 not in new.pss_stages:
                continue
            if key.split(".", 2)[2] in ("head.2.weight", "head.2.bias") and config.pss in ("2d", "both"):
                value = value[rows].clone()
        out[key] = value
    SDLMVS(new).load_state_dict(out)  # the new layout must match exactly
    return out, new
