"""Run one function over many episodes: in this process (`local`) or as Ray tasks (`ray`).

`map_tasks(fn, items, engine=...)` yields `(item, result)` pairs as they finish. `fn` must be a
module-level function (Ray pickles it by reference) that catches its own errors and returns a
result that says what went wrong; an exception that still escapes is turned into
`on_error(item, message)` so that one bad episode never ends a run over thousands.

With `engine="ray"` and no `address`, a local Ray is started on `workers` CPUs (default: all of
this machine's) and stopped afterwards; with an address (`auto`, `ray://host:10001`, `host:6379`)
the run joins that cluster and leaves it running. Each task asks Ray for `cpus_per_task` CPUs; a
worker process keeps what `fn` caches (for example the loaded model) across the tasks it runs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from tqdm import tqdm

from ctrnetx.errors import InputError

ENGINES = ("local", "ray")


def _describe(e: BaseException) -> str:
    """One line: `internal error: Type: first line of the message`."""
    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"internal error: {type(e).__name__}: {first}".strip()


@dataclass(frozen=True)
class _Failed:
    message: str


def map_tasks(
    fn: Callable[..., Any],
    items: Sequence[Any],
    args: tuple = (),
    engine: str = "local",
    address: str | None = None,
    workers: int | None = None,
    cpus_per_task: int = 1,
    on_error: Callable[[Any, str], Any] | None = None,
    desc: str = "episodes",
    progress: bool = True,
) -> Iterator[tuple[Any, Any]]:
    """Yield `(item, fn(item, *args))` for every item, in the order they finish (local: in order)."""
    if engine not in ENGINES:
        raise InputError(f"unknown engine '{engine}': use one of {', '.join(ENGINES)}")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if address and engine != "ray":
        raise InputError("--address joins a Ray cluster; use it with --engine ray")
    fail = on_error or (lambda item, message: {"error": message})
    bar = tqdm(total=len(items), desc=desc, unit="episode", disable=None if progress else True)
    try:
        if engine == "local":
            for item in items:
                try:
                    result = fn(item, *args)
                except Exception as e:  # recorded, never fatal to the run
                    result = fail(item, _describe(e))
                bar.update(1)
                yield item, result
        else:
            yield from _map_ray(fn, items, args, address, workers, cpus_per_task, fail, bar)
    finally:
        bar.close()


def _call(fn, item, *args):
    """A Ray task: `fn(item, *args)` (any callable, builtins included); an exception comes back
    as `_Failed` with its one-line description."""
    try:
        return fn(item, *args)
    except Exception as e:
        return _Failed(_describe(e))


def _map_ray(fn, items, args, address, workers, cpus_per_task, fail, bar) -> Iterator[tuple[Any, Any]]:
    try:
        import ray
    except ImportError:
        raise InputError("--engine ray needs Ray: pip install 'ctrnetx[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
            started = True
    try:
        remote = ray.remote(num_cpus=cpus_per_task, max_retries=1)(_call)
        shared = [ray.put(a) for a in (fn, *args)]  # sent to the object store once, not once per task
        pending = {remote.remote(shared[0], item, *shared[1:]): item for item in items}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                item = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as e:  # the worker died (or the task could not run)
                    result = _Failed(_describe(e))
                if isinstance(result, _Failed):
                    result = fail(item, result.message)
                bar.update(1)
                yield item, result
    finally:
        if started:
            ray.shutdown()
