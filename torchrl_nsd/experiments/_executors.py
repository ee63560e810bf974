"""Backends of :func:`~torchrl_nsd.experiments.sweep.run_sweep`: local processes or Ray tasks.

Each backend maps one function over a list of configurations and yields
``(index, result, error)`` as the runs finish, in completion order; ``error`` is the
formatted traceback of a failed run (and ``result`` is then ``None``). No distribution layer
of our own: :class:`concurrent.futures.ProcessPoolExecutor` locally, ``ray.remote`` tasks on
a cluster.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

__all__ = ["available_cores", "local_map", "ray_map"]

logger = logging.getLogger(__name__)


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS, Windows
        return max(1, os.cpu_count() or 1)


def _format_error(err: BaseException) -> str:
    return "".join(traceback.format_exception(type(err), err, err.__traceback__))


def _keep_freed_memory() -> bool:
    """Tell glibc's malloc to keep freed memory in the process (Linux; elsewhere a no-op).

    By default glibc returns the freed top of the heap to the system and serves blocks over
    128 KiB-32 MiB by ``mmap``, so each new ``[S, N, 32]`` activation of a training iteration
    page-faults its memory in again (thousands of minor faults per change test). Raising both
    thresholds to 1 GiB keeps a worker's memory at its peak (about 1 GB) and changes no number:
    measured 8 % less time per seed-iteration of the seed engine (S = 25, three alternating
    process pairs, 31.7/28.2, 28.7/26.4, 29.5/27.6 ms). Only the sweep's own worker processes
    do this; a process that imports the library keeps its allocator as it is.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not os.uname().sysname == "Linux":
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
        return bool(libc.mallopt(m_trim_threshold, 1 << 30)) and bool(libc.mallopt(m_mmap_threshold, 1 << 30))
    except (OSError, AttributeError):  # not glibc
        return False


def _init_worker() -> None:
    """One intra-op and one inter-op torch thread per worker: the runs' tensors are tiny; freed
    memory kept in the worker (:func:`_keep_freed_memory`)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    _keep_freed_memory()
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set (inter-op pool started)
        pass


def local_map(fn: Callable, items: Sequence, *, workers: int | None = None) -> Iterator[tuple]:
    """Run ``fn(item)`` for every item on ``workers`` spawned processes (``0``: in this process).

    Interrupting the consumer (Ctrl-C) cancels the runs not yet started; finished runs have
    already been yielded.
    """
    workers = available_cores() if workers is None else int(workers)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if workers == 0:
        for j, item in enumerate(items):
            try:
                result = fn(item)
            except Exception as err:  # noqa: BLE001 - reported per run, the sweep goes on
                yield j, None, _format_error(err)
            else:
                yield j, result, None
        return
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
    pool = ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=ctx, initializer=_init_worker)
    try:
        futures = {pool.submit(fn, item): j for j, item in enumerate(items)}
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except Exception as err:  # noqa: BLE001
                yield futures[fut], None, _format_error(err)
            else:
                yield futures[fut], result, None
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def ray_map(
    fn: Callable, items: Sequence, *, address: str | None = None, init_kwargs: dict | None = None
) -> Iterator[tuple]:
    """Run ``fn(item)`` for every item as a Ray task (one CPU each).

    Connects with ``ray.init(address=address, **init_kwargs)`` unless Ray is already
    initialised (and shuts it down at the end if it started it). The workers import ``fn``
    by reference: ``torchrl_nsd`` must be installed on the cluster's nodes, or shipped with
    ``init_kwargs={"runtime_env": {"py_modules": [torchrl_nsd]}}``.
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError("backend='ray' needs Ray: pip install 'torchrl_nsd[ray]' (ray>=2.9)") from err
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, **(init_kwargs or {}))
    elif address is not None:
        logger.warning("Ray is already initialised; ignoring address=%r", address)
    task = ray.remote(num_cpus=1)(fn)
    pending = {task.remote(item): j for j, item in enumerate(items)}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                j = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - ray.exceptions.RayTaskError and friends
                    yield j, None, _format_error(err)
                else:
                    yield j, result, None
    finally:
        for ref in pending:
            try:
                ray.cancel(ref)
            except Exception:  # noqa: BLE001 - best effort on interruption
                pass
        if started:
            ray.shutdown()
