"""Densify on a Ray cluster: one actor per worker loads the network once, then takes images.

``run_job(job, phases, opts)`` calls ``job.<method>(name)`` for every name of every phase
(densify: "depth" for the network maps, then "filter" for the geometric ones, which needs
all photometric maps first) on a pool of Ray actors and returns the results per phase.
Workers write their maps straight into the workspace, which must therefore lie on a
filesystem every node mounts at the same path; a task moves only a method name and an image
name to the worker and a small summary back.

Faults: a worker whose process dies is restarted (it loads the network again) and the task it
was running is retried, ``RayOptions.max_retries`` times; the maps are written atomically
with the depth map last, so an image interrupted mid-write is simply done again. A worker
that stays dead hands its images to the others. A cluster that goes away, or an address that
cannot be reached, ends the run with an SdlmvsError; a rerun resumes like any densify run.

Ray is imported here only, and only when asked for, so the CLI does not pay for it otherwise.
"""
from __future__ import annotations

import os
import socket
import sys
import threading
import time
from dataclasses import dataclass

from . import logger
from .errors import SdlmvsError

PIPELINE = 2  # tasks queued per worker, so it never waits for the driver between images
PROBE_SECONDS = 10.0  # how often a waiting driver checks that the cluster is still there
CONNECT_SECONDS = 60.0  # to join a running cluster


@dataclass
class RayOptions:
    """``address``: "local" (start Ray on this machine for the run, loopback only), "auto" (the
    cluster ``ray start`` runs on this machine) or "host:port" of a running cluster's head.
    ``workers``: actors to start; None: as many as the cluster has CPUs for (``threads`` each).
    ``threads``: torch threads (and CPUs reserved) per worker. ``max_retries``: restarts of a
    dead worker and retries of the task it was running."""

    address: str = "local"
    workers: int | None = None
    threads: int = 1
    max_retries: int = 3


def _host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise SdlmvsError(f"--ray {address!r}: expected local, auto or HOST:PORT of a Ray head "
                          "(as printed by `ray start --head`)")
    return host, int(port)


def _reachable(host: str, port: int, timeout: float = 3.0) -> str | None:
    """None when something accepts connections at host:port, else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as e:
        return e.strerror or type(e).__name__


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


def connect(address: str = "local", num_cpus: int | None = None, timeout: float = CONNECT_SECONDS) -> bool:
    """Connect this process to Ray (see :class:`RayOptions`); True when it started Ray itself.

    A process already connected stays on its cluster. ``num_cpus`` sizes a local instance.
    """
    host, port = _host_port(address) if address not in ("local", "auto") else (None, None)
    if (address == "local" or _is_loopback(host or "")) and "ray" not in sys.modules:
        # Ray swaps a loopback address for the machine's primary IP (and binds a local instance
        # there) unless told it is not a cluster; read when ray is imported.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    if ray.is_initialized():
        return False
    kwargs = dict(include_dashboard=False, configure_logging=False, log_to_driver=False)
    if address == "local":
        ray.init(num_cpus=num_cpus or os.cpu_count(), **kwargs)
        return True
    if host is not None:
        why = _reachable(host, port)
        if why:
            raise SdlmvsError(f"cannot reach the Ray cluster at {address} ({why}); start it with "
                              "`ray start --head` there, or use --ray local")
    # ray.init retries a silent or wrong peer for ever: wait for it in a thread, give up in time
    outcome: list = []

    def init():
        try:
            ray.init(address=address, **kwargs)
            outcome.append(None)
        except Exception as e:  # handed to the caller's thread
            outcome.append(e)

    thread = threading.Thread(target=init, daemon=True)
    thread.start()
    thread.join(timeout)
    if not outcome:
        raise SdlmvsError(f"no Ray cluster answered at {address} within {timeout:.0f} s "
                          "(is it the head's GCS port, as `ray start --head` printed it?)")
    if outcome[0] is not None:
        msg = str(outcome[0]).strip().splitlines()[0] if str(outcome[0]).strip() else type(outcome[0]).__name__
        raise SdlmvsError(f"cannot connect to the Ray cluster at {address}: {msg} (a cluster with token "
                          "authentication also needs RAY_AUTH_MODE=token here)")
    return False


class _Worker:
    """Holds one job per process (the job loads its network once, on first use)."""

    def __init__(self, job, threads: int):
        import torch

        torch.set_num_threads(threads)  # the same thread count gives the same floating-point sums
        if not job.dense.is_dir():
            raise SdlmvsError(f"{job.dense} is not visible on Ray node {socket.gethostname()}: the "
                              "workspace must be on a filesystem every node mounts at the same path")
        self.job = job

    def run(self, method: str, name: str):
        return getattr(self.job, method)(name)

    def pid(self) -> int:
        return os.getpid()


def _cluster_gone(gcs_address: str) -> bool:
    return _reachable(*_host_port(gcs_address)) is not None


def start_workers(job, opts: RayOptions, max_needed: int):
    """Actor handles of a pool sized by ``opts`` and the cluster (at most ``max_needed``)."""
    import ray

    cpus = int(ray.cluster_resources().get("CPU", 0))
    n = min(opts.workers or max(1, cpus // opts.threads), max(1, cpus // opts.threads), max_needed)
    if opts.workers and n < opts.workers:
        logger.warning("the Ray cluster has %d CPUs: %d workers of %d threads instead of %d",
                       cpus, n, opts.threads, opts.workers)
    gpus = 1 if str(job.device).startswith("cuda") else 0
    cls = ray.remote(_Worker).options(num_cpus=opts.threads, num_gpus=gpus, max_restarts=opts.max_retries,
                                      max_task_retries=opts.max_retries)
    logger.info("densify on Ray: %d workers x %d threads (%d CPUs in the cluster)", n, opts.threads, cpus)
    # the job inline (a few kB without a caller's model): a restarted worker gets it again
    return [cls.remote(job, opts.threads) for _ in range(n)]


def run_tasks(actors, method: str, names: list[str], gcs_address: str, bar=None) -> dict:
    """``{name: actor.run(method, name)}`` over the pool; dead workers' names go to the others."""
    import ray
    from ray.exceptions import RayActorError, RayTaskError

    results = {}
    queue = list(reversed(names))
    alive = list(range(len(actors)))
    load = [0] * len(actors)
    inflight = {}
    last_error = ""
    while queue or inflight:
        for i in sorted(alive, key=lambda i: load[i]):
            while queue and load[i] < PIPELINE:
                name = queue.pop()
                inflight[actors[i].run.remote(method, name)] = (i, name)
                load[i] += 1
        if not inflight:
            raise SdlmvsError(f"every Ray worker died; last error: {last_error}")
        ready, _ = ray.wait(list(inflight), num_returns=1, timeout=PROBE_SECONDS)
        if not ready:
            if _cluster_gone(gcs_address):
                raise SdlmvsError(f"the Ray cluster at {gcs_address} went away mid-run; "
                                  "finished images are kept: rerun to resume")
            continue
        i, name = inflight.pop(ready[0])
        load[i] -= 1
        try:
            results[name] = ray.get(ready[0])
        except RayTaskError as e:  # our own error inside the task: raise it as it is
            raise e.cause from None
        except RayActorError as e:
            # restarts spent (or its node is gone): the worker's images go to the others
            if _cluster_gone(gcs_address):
                raise SdlmvsError(f"the Ray cluster at {gcs_address} went away mid-run; "
                                  "finished images are kept: rerun to resume") from None
            last_error = str(e).strip().splitlines()[0]
            if i in alive:
                alive.remove(i)
                logger.warning("Ray worker %d is gone (%s); %d left", i, last_error, len(alive))
            queue.append(name)
            continue
        if bar is not None:
            bar.update(1)
    return results


def run_job(job, phases: list[tuple[str, list[str]]], opts: RayOptions = RayOptions()) -> dict[str, dict]:
    """Run ``job.<method>(name)`` for each (method, names) phase in turn on a Ray worker pool."""
    from tqdm import tqdm

    total = sum(len(names) for _, names in phases)
    if total == 0:
        return {method: {} for method, _ in phases}
    t0 = time.perf_counter()
    started = connect(opts.address, (opts.workers or 0) * opts.threads or None)
    import ray

    actors = []
    try:
        gcs = ray.get_runtime_context().gcs_address
        actors = start_workers(job, opts, max(len(names) for _, names in phases))
        out = {}
        with tqdm(total=total, desc="densify", unit="task", disable=None) as bar:
            for method, names in phases:
                bar.set_postfix_str(method)
                out[method] = run_tasks(actors, method, names, gcs, bar)
        logger.debug("Ray: %d tasks in %.1f s", total, time.perf_counter() - t0)
        return out
    finally:
        for a in actors:
            try:
                ray.kill(a)
            except Exception:  # a cluster already gone has nothing left to kill
                pass
        if started:
            ray.shutdown()
