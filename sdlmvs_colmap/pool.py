"""Densify on a pool of processes on this machine: ``workers`` x ``threads`` torch threads.

On a CPU, two 1-thread processes densify the 40-photo family-B rig flight 1.55x faster than
one 2-thread process (305 against 473 s, ``docs/results/end_to_end_B_rig_truth_{pool,serial}.json``):
the network's ops do not scale linearly with threads, and each worker's filter, reads and
writes run while the other computes. ``run_local`` takes the same (method, name, deps) tasks as
:func:`sdlmvs_colmap.distributed.run_job`: each starts once its deps are done, filters ahead of
depth maps, so an image is finished as soon as it can be. Workers are spawned (not forked: a
forked torch can hang on its thread pool) and load the network once each.
"""
from __future__ import annotations

import collections
import multiprocessing
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from .errors import SdlmvsError

_job = None  # the worker process's job


class TaskGraph:
    """(method, name, deps) tasks, each ``ready`` once every dep in the set has ``finished``
    (deps outside the set count as done). Shared by this pool and the Ray one."""

    def __init__(self, tasks: list[tuple[str, str, tuple]]):
        keys = {(m, n) for m, n, _ in tasks}
        self.ready: collections.deque = collections.deque()
        self._waiting: dict[tuple, set] = {}
        self._dependents: dict[tuple, list] = {}
        for method, name, deps in tasks:
            unmet = {d for d in deps if d in keys}
            if unmet:
                self._waiting[(method, name)] = unmet
                for d in unmet:
                    self._dependents.setdefault(d, []).append((method, name))
            else:
                self.ready.append((method, name))

    def finished(self, key: tuple) -> None:
        for k in self._dependents.pop(key, ()):
            self._waiting[k].discard(key)
            if not self._waiting[k]:
                del self._waiting[k]
                self.ready.appendleft(k)  # short, and it finishes an image: ahead of the queue


def _exit_with_parent(parent: int) -> None:
    """End this worker once ``parent`` is gone: a killed densify would otherwise leave its
    workers waiting on the task queue for ever, each holding a network and its memory."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _init(job, threads: int) -> None:
    global _job
    import cv2
    import torch

    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()

    torch.set_num_threads(threads)  # the same thread count gives the same floating-point sums
    cv2.setNumThreads(threads)  # densify's refinement (refine.py): no oversubscription
    _job = job


def _run(method: str, name: str):
    return getattr(_job, method)(name)


def cpu_cores() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_workers(n_tasks: int, bytes_per_worker: float, max_workers: int = 4) -> int:
    """Workers worth starting for ``n_tasks`` images: one per core, at most ``max_workers``,
    as many as the free memory holds at ``bytes_per_worker``, and 1 (run in this process)
    below four images a worker, where starting them costs more than they save."""
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        free = float("inf")
    n = min(cpu_cores(), max_workers, max(1, int(free // bytes_per_worker)))
    while n > 1 and n_tasks < 4 * n:
        n -= 1
    return n


def run_local(job, tasks: list[tuple[str, str, tuple]], workers: int, threads: int, bar=None) -> dict[str, dict]:
    """``{method: {name: job.<method>(name)}}`` for (method, name, deps) ``tasks`` run on
    ``workers`` spawned processes of ``threads`` torch threads each."""
    out: dict[str, dict] = {m: {} for m, _, _ in tasks}
    graph = TaskGraph(tasks)
    ctx = multiprocessing.get_context("spawn")
    try:
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init, initargs=(job, threads)) as pool:
            inflight = {}
            while graph.ready or inflight:
                while graph.ready and len(inflight) < workers + 1:  # one queued: no worker waits for us
                    key = graph.ready.popleft()
                    inflight[pool.submit(_run, *key)] = key
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in done:
                    key = inflight.pop(f)
                    out[key[0]][key[1]] = f.result()  # a worker's own error is raised as it is
                    graph.finished(key)
                    if bar is not None:
                        bar.update(1)
    except BrokenProcessPool:
        raise SdlmvsError("a densify worker process died (out of memory?); the finished images are kept: "
                          "rerun to resume, with --workers 1 to use less memory") from None
    return out
