"""Bench helper: what machine a timing came from (timings differ 2x between CPU models)."""
from __future__ import annotations

import os
from pathlib import Path


def machine() -> dict:
    """CPU model, cores this process may use, and whether it has AMX / AVX-512-BF16."""
    from sdlmvs_colmap.model.layers import cpu_has_fast_bf16

    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), None)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": model, "cores": cores, "amx_or_avx512_bf16": cpu_has_fast_bf16()}
