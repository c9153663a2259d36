"""Independent jobs run in this process, in a local pool of spawned processes, or as Ray tasks.

The callers (``data simulate``, ``bench sim``) make each job's output depend only on the job,
write it from inside the job (atomically), and skip jobs whose output exists: so a run gives
the same files whatever the executor, the number of workers or the order jobs finish in, and a
killed run resumes. This module only schedules; results come back as jobs finish.

Executors:

* ``local`` -- ``workers == 1``: in this process, in order; else a ``spawn`` pool of
  ``workers`` processes (each job in a fresh interpreter's state: no forked PyBullet or torch).
* ``ray`` -- one Ray task per job (1 CPU each), at most ``4 x`` the cluster's CPUs in flight.
  ``address=None`` starts a local Ray instance with ``workers`` CPUs; ``address='auto'`` or
  ``'ray://host:10001'`` joins a running cluster, whose nodes must have stackgrasp installed
  and see the output folder (a shared filesystem). Ray is an optional extra
  (``pip install "stackgrasp[ray]"``).
"""

from __future__ import annotations

import functools
import pickle
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from stackgrasp.errors import StackgraspError

__all__ = ["EXECUTORS", "run_jobs"]

EXECUTORS = ("local", "ray")
IN_FLIGHT_PER_CPU = 4

J = TypeVar("J")
R = TypeVar("R")


def run_jobs(fn: Callable[[J], R], jobs: Sequence[J], workers: int = 1, executor: str = "local",
             address: str | None = None) -> Iterator[R]:
    """Yield ``fn(job)`` for every job as it finishes (module docstring). ``fn`` must be a module-level
    function (picklable); its exceptions propagate (the remaining jobs are cancelled)."""
    if executor not in EXECUTORS:
        raise StackgraspError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers < 1:
        raise StackgraspError(f"workers: expected at least 1, got {workers}")
    if address is not None and executor != "ray":
        raise StackgraspError("--address needs --executor ray")
    if executor == "ray":
        yield from _ray(fn, jobs, workers, address)
    elif workers == 1 or len(jobs) <= 1:
        for job in jobs:
            yield fn(job)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(processes=min(workers, len(jobs))) as pool:
            yield from pool.imap_unordered(functools.partial(_in_worker, fn), jobs, chunksize=1)


def _ray(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, address: str | None) -> Iterator[Any]:
    try:
        import ray
    except ImportError:
        raise StackgraspError('--executor ray needs Ray: pip install "stackgrasp[ray]"') from None
    started = not ray.is_initialized()
    if started:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:
            kwargs["num_cpus"] = workers
        try:
            ray.init(address=address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise StackgraspError(f"could not start or reach Ray{f' at {address}' if address else ''}: {err}") from None
    task = ray.remote(num_cpus=1)(_apply)  # a plain function: Ray takes no builtins or callables as tasks
    limit = max(1, IN_FLIGHT_PER_CPU * int(ray.cluster_resources().get("CPU", workers)))
    pending: list[Any] = []
    nxt = 0
    try:
        while nxt < len(jobs) or pending:
            while nxt < len(jobs) and len(pending) < limit:
                pending.append(task.remote(fn, jobs[nxt]))
                nxt += 1
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as err:  # the job's own exception, as its own type
                    raise err.as_instanceof_cause() from None
                yield result
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def _apply(fn: Callable[[Any], Any], job: Any) -> Any:
    return fn(job)


def _in_worker(fn: Callable[[Any], Any], job: Any) -> Any:
    """``fn(job)`` in a pool process. An error that would not rebuild in the parent (an exception
    class whose ``__init__`` takes other arguments than its ``args``: the pool's result thread dies
    on it and the pool hangs) is sent as a :class:`StackgraspError` with its type and message."""
    try:
        return fn(job)
    except Exception as err:
        try:
            pickle.loads(pickle.dumps(err))
        except Exception:
            raise StackgraspError(f"{type(err).__name__} in a worker process: {err}") from None
        raise
