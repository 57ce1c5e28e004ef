"""Where the per-video work runs: ``local`` (this machine: in-process or a process pool) or ``ray``.

Both executors take the same worker functions and tasks and yield ``(task index, result dict)`` as
tasks finish, so the progress bar and the summary stay live and the stages never know which one ran
them. A worker that dies (killed, out of memory) becomes a ``worker_lost`` status row once its retries
are spent; it never stops the run.

This module holds what both share (the protocols, `Resources`, `lost_row`) and the local executor;
`curate.ray_executor` holds the Ray one, and `curate.pipeline.make_executor` picks between them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from multiprocessing.managers import BaseManager
from typing import Protocol, TypeVar

from rich.console import Console

from kbr.curate.download.limiter import DownloadLimiter, LimiterClient, Limits
from kbr.curate.status import CRASHED, IO_ERROR, LOST, StageResult
from kbr.curate.util import die_with_parent, disk_error, release_inherited_locks, usable_cpus, worker_count

GiB = 1 << 30
EXECUTORS = ("local", "ray")
console = Console(stderr=True)  # the one the progress bars draw on (`curate.pipeline` uses it too)


STAGES = ("download", "shots", "frames", "intrinsics")  # one name per stage: CLI, executor label, Ray key


class Task(Protocol):
    """A stage's unit of work: one video (tasks are picklable dataclasses)."""

    @property
    def video_id(self) -> str:
        """The video this task is about."""
        ...


T = TypeVar("T", bound=Task)


class SharedLimiter(Protocol):
    """The download budget every worker of a run shares (`curate.download.limiter.DownloadLimiter`)."""

    def try_acquire(self, holder: str) -> float:
        """0 when `holder` may start now, else the seconds to wait before asking again."""
        ...

    def renew(self, holder: str) -> bool:
        """Keep `holder`'s slot; False when it was lost."""
        ...

    def release(self, holder: str) -> None:
        """Give `holder`'s slot back."""
        ...

    def pause(self, seconds: float) -> None:
        """Hold every start for `seconds` (a rate limit was seen)."""
        ...

    def renew_every(self) -> float:
        """How often a holder must renew, s."""
        ...

    def stats(self) -> dict:
        """What the limiter granted this run."""
        ...


class Executor(Protocol):
    """Runs one stage's worker over its tasks, wherever the run asked for (`LocalExecutor`, `RayExecutor`)."""

    name: str

    def map(self, fn: Callable[[T], StageResult], tasks: Sequence[T], stage: str) -> Iterator[tuple[int, StageResult]]:
        """Yield ``(task index, result)`` as tasks finish; a worker that dies or raises is a status row."""
        ...

    def close(self) -> None:
        """Release pools, actors and the Ray instance this executor started."""
        ...

    def threads(self, stage: str) -> int:
        """Native threads one task of `stage` may use."""
        ...

    def limiter(self) -> SharedLimiter:
        """The download limiter every worker of this run shares."""
        ...


class ExecutorError(RuntimeError):
    """The executor cannot start (Ray missing, cluster unreachable): the run has not begun."""


@dataclass(frozen=True)
class Resources:
    """One task's request on Ray. ``gpus="auto"``: one GPU when the stage can use one and the cluster has one."""

    cpus: float = 1.0
    memory_gb: float = 0.0
    gpus: float | str = 0.0


STAGE_RESOURCES = {
    "download": Resources(cpus=0.5, memory_gb=0.5),
    "shots": Resources(cpus=1, memory_gb=2),
    "frames": Resources(cpus=1, memory_gb=2),
    "intrinsics": Resources(cpus=4, memory_gb=8, gpus="auto"),
}
assert tuple(STAGE_RESOURCES) == STAGES


@dataclass(frozen=True)
class RayOptions:
    """Where `RayExecutor` runs and what each stage's tasks ask for."""

    address: str | None = None  # an existing cluster ("auto", "ray://host:10001"); None starts a local instance
    num_cpus: int | None = None  # size of the local instance (None: every core)
    resources: tuple[tuple[str, Resources], ...] = ()  # per-stage overrides of STAGE_RESOURCES


def parse_resources(items: tuple[str, ...]) -> tuple[tuple[str, Resources], ...]:
    """``STAGE:cpus=2,memory_gb=4,gpus=1`` overrides, merged over the stage's defaults."""
    out = []
    for item in items:
        stage, sep, rest = item.partition(":")
        if not sep or stage not in STAGE_RESOURCES:
            raise ValueError(f"--ray-resources {item!r}: expected STAGE:KEY=VALUE[,KEY=VALUE] with STAGE one of "
                             f"{', '.join(STAGE_RESOURCES)}")
        values: dict[str, float | str] = {}
        for pair in filter(None, rest.split(",")):
            key, eq, value = pair.partition("=")
            if not eq or key not in ("cpus", "memory_gb", "gpus"):
                raise ValueError(f"--ray-resources {item!r}: {pair!r} is not cpus=, memory_gb= or gpus=")
            try:
                values[key] = "auto" if key == "gpus" and value == "auto" else float(value)
            except ValueError:
                raise ValueError(f"--ray-resources {item!r}: {value!r} is not a number") from None
            if values[key] != "auto" and values[key] < 0:
                raise ValueError(f"--ray-resources {item!r}: {key} must not be negative")
        out.append((stage, replace(STAGE_RESOURCES[stage], **values)))
    return tuple(out)


def raised_row(task: Task, e: BaseException) -> StageResult:
    """The row of a task whose worker raised `e`: ``io_error`` for a disk's fault (full disk), else a bug."""
    return lost_row(task, f"{type(e).__name__}: {e}", IO_ERROR if disk_error(e) else CRASHED)


def lost_row(task: Task, error: str, status: str = LOST) -> StageResult:
    """The row of a task the executor could not get a result for (`LOST` or `CRASHED`)."""
    first = error.strip().splitlines()[0][:500] if error.strip() else "worker lost"
    return {"video_id": task.video_id, "status": status, "error": first, "cached": False}


class _Manager(BaseManager):
    pass


_STARTED = None  # a pool worker's view of the round's shared array: task index -> pid of the worker running it


def _worker_init(parent: int, started=None) -> None:
    """Pool worker start: die with the driver, keep the run lock (`curate.util.die_with_parent`)."""
    global _STARTED
    _STARTED = started
    die_with_parent(parent)


def _tracked(fn: Callable[[T], StageResult], i: int, task: T) -> StageResult:
    """Run `fn` on task `i` in a pool worker, after saying which process runs it (`LocalExecutor.map`)."""
    if _STARTED is not None:
        _STARTED[i] = os.getpid()
    return fn(task)


def _dead_on_their_own(processes: dict) -> set[int]:
    """Pids of the pool's processes that died by themselves, not stopped (SIGTERM) by the broken pool."""
    import signal

    return {pid for pid, p in processes.items() if p.exitcode not in (None, 0, -signal.SIGTERM)}


def _helper_init(parent: int) -> None:
    """The limiter's manager process: die with the driver, and never hold the run lock."""
    release_inherited_locks()
    die_with_parent(parent)


_Manager.register("Limiter", DownloadLimiter)


class LocalExecutor:
    """``jobs`` processes on this machine (jobs=1: in this process).

    A worker process that dies breaks the whole pool (the pool stops the other workers); the tasks that had not
    finished are run again in a fresh pool. Each worker says which task it runs, so only the task whose worker
    died counts a death: after `retries` + 1 deaths it is a `LOST` row, as Ray would make it. Workers die
    with the driver (kill -9 included) and hold the run lock while they live (`curate.util.die_with_parent`).
    """

    name = "local"

    def __init__(self, jobs: int = 1, limits: Limits | None = None, retries: int = 3) -> None:
        self.jobs = worker_count(jobs, jobs)  # never more than the CPUs (the videos: per `map`)
        self.limits = limits or Limits()
        self.retries = retries
        self._manager: _Manager | None = None
        self._limiter = None

    def threads(self, stage: str) -> int:
        """Native threads one task of `stage` may use: the machine shared among the jobs."""
        return max(1, usable_cpus() // max(1, self.jobs))

    def limiter(self) -> SharedLimiter:
        """The download limiter every worker of this run shares."""
        if self._limiter is None:
            if self.jobs <= 1:
                self._limiter = DownloadLimiter(self.limits)
            else:
                self._manager = _Manager()
                self._manager.start(_helper_init, (os.getpid(),))
                self._limiter = LimiterClient(self._manager.Limiter(self.limits))
        return self._limiter

    def map(self, fn: Callable[[T], StageResult], tasks: Sequence[T], stage: str) -> Iterator[tuple[int, StageResult]]:
        """Yield ``(task index, result)`` as tasks finish (see `Executor.map`)."""
        if self.jobs <= 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                try:
                    result = fn(task)
                except Exception as e:  # fn raised: a bug (or a full disk), reported in the row; the others go on
                    result = raised_row(task, e)
                yield i, result
            return
        import multiprocessing

        todo, deaths = list(range(len(tasks))), [0] * len(tasks)
        while todo:
            broken = []
            started = multiprocessing.Array("l", len(tasks), lock=False)  # task index -> pid running it (0: none)
            workers = worker_count(self.jobs, len(todo))  # (the CPUs, the videos left)
            with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init,
                                     initargs=(os.getpid(), started)) as pool:
                processes = getattr(pool, "_processes", {})  # (the very dict the pool fills as it starts them)
                futures = {pool.submit(_tracked, fn, i, tasks[i]): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        broken.append(i)
                        continue
                    except Exception as e:  # fn raised: a bug (or a full disk), reported in the row, not retried
                        result = raised_row(tasks[i], e)
                    yield i, result
                processes = dict(processes or {})
            if not broken:
                return
            # The pool stops every worker when one dies; only the tasks the dead ones were running count a death,
            # the others (waiting, or stopped half-way by the pool) run again as if nothing happened. When the
            # dead worker cannot be told (stopped by a SIGTERM of its own), every task that had started counts one.
            dead = _dead_on_their_own(processes)
            charged = [i for i in broken if started[i] in dead] or [i for i in broken if started[i]] or broken
            for i in charged:
                deaths[i] += 1
            for i in charged:
                if deaths[i] > self.retries:
                    code = next((p.exitcode for pid, p in processes.items() if pid == started[i]), None)
                    how = f" (signal {-code})" if isinstance(code, int) and code < 0 else ""
                    yield i, lost_row(tasks[i], f"worker process died{how} while running it, "
                                                f"{deaths[i]} time{'s' if deaths[i] > 1 else ''}")
            todo = sorted(i for i in broken if deaths[i] <= self.retries)

    def close(self) -> None:
        """Shut down the limiter's manager process, if one was started."""
        if self._manager is not None:
            self._manager.shutdown()
            self._manager, self._limiter = None, None
