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

from kbr.curate.download.limiter import DownloadLimiter, Limits
from kbr.curate.status import CRASHED, IO_ERROR, LOST, StageResult
from kbr.curate.util import die_with_parent, disk_error, release_inherited_locks, worker_count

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


def _worker_init(parent: int) -> None:
    """Pool worker start: die with the driver, keep the run lock (`curate.util.die_with_parent`)."""
    die_with_parent(parent)


def _helper_init(parent: int) -> None:
    """The limiter's manager process: die with the driver, and never hold the run lock."""
    release_inherited_locks()
    die_with_parent(parent)


_Manager.register("Limiter", DownloadLimiter)


class LocalExecutor:
    """``jobs`` processes on this machine (jobs=1: in this process).

    A worker process that dies breaks the whole pool, and nothing tells which task killed it; so the
    tasks that had not finished are run again in a fresh pool, up to `retries` times, as Ray would. Workers die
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
        return max(1, (os.cpu_count() or 1) // max(1, self.jobs))

    def limiter(self) -> SharedLimiter:
        """The download limiter every worker of this run shares."""
        if self._limiter is None:
            if self.jobs <= 1:
                self._limiter = DownloadLimiter(self.limits)
            else:
                self._manager = _Manager()
                self._manager.start(_helper_init, (os.getpid(),))
                self._limiter = self._manager.Limiter(self.limits)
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
        todo, error = list(range(len(tasks))), ""
        for _ in range(self.retries + 1):
            broken = []
            workers = worker_count(self.jobs, len(todo))  # (the CPUs, the videos left)
            with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(os.getpid(),)) as pool:
                futures = {pool.submit(fn, tasks[i]): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        result = fut.result()
                    except BrokenProcessPool as e:
                        broken.append(i)
                        error = f"worker process died: {type(e).__name__}: {e}"
                        continue
                    except Exception as e:  # fn raised: a bug (or a full disk), reported in the row, not retried
                        result = raised_row(tasks[i], e)
                    yield i, result
            if not broken:
                return
            todo = sorted(broken)
        for i in todo:
            yield i, lost_row(tasks[i], error)

    def close(self) -> None:
        """Shut down the limiter's manager process, if one was started."""
        if self._manager is not None:
            self._manager.shutdown()
            self._manager, self._limiter = None, None
