"""Executors: run the independent units of a study (training seeds, evaluation shards, SUMO
episodes) on a local process pool or as Ray tasks.

An executor has one method that matters, :meth:`Executor.map`: it calls ``fn(*args)`` for every
tuple of ``items`` and yields ``(position, result)`` pairs as the units finish (completion order;
callers that need an order sort by position). Every unit is seeded by its own arguments, so the
results do not depend on the executor, the number of workers or the completion order.

- ``process`` (the default): ``concurrent.futures.ProcessPoolExecutor`` with ``spawn`` workers;
  ``workers=1`` (or a single unit) runs inline in this process.
- ``ray``: every unit is a Ray task (``ray.remote(num_cpus=1)``), on a local Ray instance by
  default (``ray.init()`` starts one) or on a running cluster given its address
  (``ray://head:10001`` or ``auto``). Ray is an optional extra (``pip install dqjl_marl[ray]``),
  imported only here, only when this executor is built. On a cluster the workers need
  ``dqjl_marl`` installed and, for units that read or write run folders (training, trained
  policies), the output folder on a shared filesystem.

Hand-written rather than ``ray.util.multiprocessing.Pool``: that pool would hide per-unit
failures and timeouts, which the SUMO study needs (``errors="return"``, ``timeout_s``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

EXECUTORS = ("process", "ray")


@dataclass
class TaskError:
    """A unit that failed (only yielded with ``errors="return"``)."""

    message: str
    timed_out: bool = False


class Executor:
    """Base class: ``map`` runs ``fn(*args)`` for each ``args`` in ``items``."""

    name = "base"
    workers: int = 1

    def map(
        self,
        fn: Callable[..., Any],
        items: Sequence[tuple[Any, ...]],
        errors: str = "raise",
        timeout_s: float | None = None,
    ) -> Iterator[tuple[int, Any]]:
        """Yield ``(position in items, fn(*items[position]))`` as units finish.

        Args:
            fn: a module-level function (picklable by reference).
            items: argument tuples, one per unit.
            errors: ``raise`` (the first failure propagates) or ``return`` (a failed unit
                yields a :class:`TaskError`).
            timeout_s: wall-clock limit per unit (Ray only: the task is cancelled and yields a
                timed-out :class:`TaskError`; the process pool ignores it).
        """
        raise NotImplementedError

    def close(self) -> None:
        """Release resources (no-op by default)."""

    def describe(self) -> str:
        return f"{self.name} ({self.workers} workers)"

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_errors(errors: str) -> None:
    if errors not in ("raise", "return"):
        raise ValueError(f"errors = {errors!r} is invalid; valid: raise, return")


class ProcessExecutor(Executor):
    """A local pool of spawned processes; ``workers=1`` runs inline (the project's default)."""

    name = "process"

    def __init__(self, workers: int | None = None) -> None:
        workers = os.cpu_count() or 1 if workers is None else int(workers)
        if workers < 1:
            raise ValueError(f"workers = {workers} is invalid; valid: >= 1")
        self.workers = workers

    def map(self, fn, items, errors="raise", timeout_s=None):
        _check_errors(errors)
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for i, args in enumerate(items):
                try:
                    res = fn(*args)
                except Exception as exc:
                    if errors == "raise":
                        raise
                    res = TaskError(f"{type(exc).__name__}: {exc}")
                yield i, res
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(self.workers, len(items)), mp_context=ctx) as ex:
            futs = {ex.submit(fn, *args): i for i, args in enumerate(items)}
            try:
                for f in as_completed(futs):
                    try:
                        res = f.result()
                    except Exception as exc:
                        if errors == "raise":
                            raise
                        res = TaskError(f"{type(exc).__name__}: {exc}")
                    yield futs[f], res
            finally:
                for f in futs:
                    f.cancel()


class RayExecutor(Executor):
    """Units as Ray tasks (one CPU each) on a local instance or a cluster."""

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        init_kwargs: dict[str, Any] | None = None,
    ) -> None:
        """
        Args:
            address: ``None`` starts (or joins) a local Ray instance; ``auto`` or
                ``ray://host:10001`` connects to a running cluster.
            workers: most tasks in flight at once (default: the cluster's CPUs); on a local
                instance also its ``num_cpus``.
            init_kwargs: extra ``ray.init`` keywords (tests: ``include_dashboard=False``).
        """
        ray = import_ray()
        if workers is not None and int(workers) < 1:
            raise ValueError(f"workers = {workers} is invalid; valid: >= 1")
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"log_to_driver": False}
            if address is None:  # a local instance: no dashboard, `workers` CPUs
                kw["include_dashboard"] = False
                if workers is not None:
                    kw["num_cpus"] = int(workers)
            kw.update(init_kwargs or {})
            ray.init(address=address, **kw)
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = int(workers) if workers is not None else max(cpus, 1)
        self.address = address
        self._remote: dict[Callable, Any] = {}

    def describe(self) -> str:
        where = self.address or "local instance"
        return f"ray ({where}, {self.workers} tasks in flight)"

    def _task(self, fn: Callable) -> Any:
        if fn not in self._remote:
            # max_retries=0: a crashed unit is reported (and retried by the caller if it wants),
            # not silently rerun by Ray.
            self._remote[fn] = self._ray.remote(num_cpus=1, max_retries=0)(fn)
        return self._remote[fn]

    def map(self, fn, items, errors="raise", timeout_s=None):
        _check_errors(errors)
        ray = self._ray
        task = self._task(fn)
        items = list(items)
        pending = list(range(len(items)))[::-1]
        running: dict[Any, tuple[int, float]] = {}
        try:
            while pending or running:
                while pending and len(running) < self.workers:
                    i = pending.pop()
                    running[task.remote(*items[i])] = (i, time.monotonic())
                done, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
                for ref in done:
                    i, _t0 = running.pop(ref)
                    try:
                        res = ray.get(ref)
                    except Exception as exc:
                        if errors == "raise":
                            raise
                        res = TaskError(_ray_message(exc))
                    yield i, res
                if timeout_s is not None:
                    now = time.monotonic()
                    for ref, (i, t0) in list(running.items()):
                        if now - t0 > timeout_s:
                            ray.cancel(ref, force=True)
                            running.pop(ref)
                            err = TaskError(f"timeout after {timeout_s:g} s (task cancelled)", True)
                            if errors == "raise":
                                raise TimeoutError(err.message)
                            yield i, err
        finally:
            for ref in running:
                ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False


def _ray_message(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)
    if cause is not None:
        return f"{type(cause).__name__}: {cause}"
    return f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc) else ''}"


def import_ray():
    """``import ray`` with a clear error naming the extra when it is missing."""
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray executor needs Ray: pip install 'dqjl_marl[ray]' (or pip install -c "
            "constraints.txt ray); the default --executor process needs nothing"
        ) from None
    return ray


def make_executor(
    kind: str | Executor | None = "process",
    workers: int | None = None,
    address: str | None = None,
    init_kwargs: dict[str, Any] | None = None,
) -> Executor:
    """``process`` (default) or ``ray`` (``address``: None = local instance); an Executor is
    returned as is."""
    if isinstance(kind, Executor):
        return kind
    kind = kind or "process"
    if kind == "process":
        if address:
            raise ValueError("--ray-address needs --executor ray")
        return ProcessExecutor(workers)
    if kind == "ray":
        return RayExecutor(address=address, workers=workers, init_kwargs=init_kwargs)
    raise ValueError(f"executor {kind!r} is invalid; valid: {', '.join(EXECUTORS)}")


__all__ = [
    "EXECUTORS",
    "Executor",
    "ProcessExecutor",
    "RayExecutor",
    "TaskError",
    "import_ray",
    "make_executor",
]
