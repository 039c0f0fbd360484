"""Work on a Ray cluster: one actor per worker holds the job (densify's loads the network once).

``run_job(job, tasks, opts)`` calls ``job.<method>(name)`` for every (method, name, deps) task
on a pool of Ray actors, each task once its deps are done, and returns the results. densify
sends "depth" (network maps) for each image and "filter" (geometric maps) for each image
after the depth of the image and of its sources: filters run while the network still works
on other images, so the filter's compute and reads hide behind the network's.
Split-merge runs its blocks' SfM and fusion the same way ("sfm", "fuse": one task per block).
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
        import cv2
        import torch

        torch.set_num_threads(threads)  # the same thread count gives the same floating-point sums
        cv2.setNumThreads(threads)  # densify's refinement (refine.py): no oversubscription
        if not job.shared_dir.is_dir():
            raise SdlmvsError(f"{job.shared_dir} is not visible on Ray node {socket.gethostname()}: the "
                              "workspace must be on a filesystem every node mounts at the same path")
        self.job = job

    def run(self, method: str, name: str):
        return getattr(self.job, method)(name)


def _cluster_gone(gcs_address: str) -> bool:
    return _reachable(*_host_port(gcs_address)) is not None


def start_workers(job, opts: RayOptions, max_needed: int, what: str = "densify"):
    """Actor handles of a pool sized by ``opts`` and the cluster (at most ``max_needed``)."""
    import ray

    res = ray.cluster_resources()
    cpus, gpus = int(res.get("CPU", 0)), (1 if str(job.device).startswith("cuda") else 0)
    fit = max(1, cpus // opts.threads)
    if gpus:  # one GPU per worker; a worker that can never be placed would wait for ever
        fit = min(fit, int(res.get("GPU", 0)))
        if fit == 0:
            raise SdlmvsError(f"--device {job.device} but the Ray cluster has no GPU; use --device cpu")
    if opts.workers and opts.workers > fit:
        logger.warning("the Ray cluster has room for %d workers of %d threads, not %d", fit, opts.threads,
                       opts.workers)
    n = min(opts.workers or fit, fit, max_needed)
    cls = ray.remote(_Worker).options(num_cpus=opts.threads, num_gpus=gpus, max_restarts=opts.max_retries,
                                      max_task_retries=opts.max_retries)
    logger.info("%s on Ray: %d workers x %d threads (%d CPUs in the cluster)", what, n, opts.threads, cpus)
    # the job inline (a few kB without a caller's model): a restarted worker gets it again
    return [cls.remote(job, opts.threads) for _ in range(n)]


def run_tasks(actors, tasks: list[tuple[str, str, tuple]], gcs_address: str, bar=None) -> dict:
    """``{(method, name): actor.run(method, name)}`` for (method, name, deps) ``tasks`` on the pool.

    A task starts once every (method, name) in its ``deps`` has finished (deps outside
    ``tasks`` count as done). A dead worker's tasks go to the others.
    """
    import ray
    from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError

    from .pool import TaskGraph

    graph = TaskGraph(tasks)
    ready = graph.ready
    results = {}
    alive = list(range(len(actors)))
    load = [0] * len(actors)
    inflight = {}
    last_error = ""
    while ready or inflight:
        for i in sorted(alive, key=lambda i: load[i]):
            while ready and load[i] < PIPELINE:
                key = ready.popleft()
                inflight[actors[i].run.remote(*key)] = (i, key)
                load[i] += 1
        if not inflight:
            raise SdlmvsError(f"every Ray worker died; last error: {last_error}")
        done, _ = ray.wait(list(inflight), num_returns=1, timeout=PROBE_SECONDS)
        if not done:
            if _cluster_gone(gcs_address):
                raise SdlmvsError(f"the Ray cluster at {gcs_address} went away mid-run; "
                                  "finished images are kept: rerun to resume")
            continue
        i, key = inflight.pop(done[0])
        load[i] -= 1
        try:
            results[key] = ray.get(done[0])
        except RayTaskError as e:  # our own error inside the task: raise it as it is
            raise e.cause from None
        except ActorUnavailableError:  # restarting: it will take work again
            ready.appendleft(key)
            continue
        except RayActorError as e:
            if e.actor_init_failed:  # every worker would fail alike: say why, once
                ours = [ln.split("SdlmvsError: ", 1)[1] for ln in str(e).splitlines() if "SdlmvsError: " in ln]
                raise SdlmvsError(ours[-1] if ours else f"a Ray worker failed to start: {e}") from None
            # restarts spent (or its node is gone): the worker's tasks go to the others
            if _cluster_gone(gcs_address):
                raise SdlmvsError(f"the Ray cluster at {gcs_address} went away mid-run; "
                                  "finished images are kept: rerun to resume") from None
            last_error = str(e).strip().splitlines()[0]
            if i in alive:
                alive.remove(i)
                logger.warning("Ray worker %d is gone (%s); %d left", i, last_error, len(alive))
            ready.appendleft(key)
            continue
        graph.finished(key)
        if bar is not None:
            bar.update(1)
    return results


def run_job(job, tasks: list[tuple[str, str, tuple]], opts: RayOptions = RayOptions(),
            what: str = "densify") -> dict[str, dict]:
    """Run ``job.<method>(name)`` for each (method, name, deps) task on a Ray worker pool, each
    after its deps; returns ``{method: {name: result}}``. ``job`` is picklable and has
    ``shared_dir`` (the workspace every node must see) and ``device``; ``what`` names the
    work in the log and on the progress bar."""
    from tqdm import tqdm

    out: dict[str, dict] = {m: {} for m, _, _ in tasks}
    if not tasks:
        return out
    t0 = time.perf_counter()
    started = connect(opts.address, (opts.workers or 0) * opts.threads or None)
    import ray

    actors = []
    try:
        gcs = ray.get_runtime_context().gcs_address
        actors = start_workers(job, opts, len(tasks), what)
        with tqdm(total=len(tasks), desc=what, unit="task", disable=None) as bar:
            for (method, name), res in run_tasks(actors, tasks, gcs, bar).items():
                out[method][name] = res
        logger.debug("Ray: %d tasks in %.1f s", len(tasks), time.perf_counter() - t0)
        return out
    finally:
        for a in actors:
            try:
                ray.kill(a)
            except Exception:  # a cluster already gone has nothing left to kill
                pass
        if started:
            ray.shutdown()
