"""Where the per-video work runs: ``local`` (this machine: in-process or a process pool) or ``ray``.

Both executors take the same worker functions and tasks and yield ``(task index, result dict)`` as
tasks finish, so the progress bar and the summary stay live and the stages never know which one ran
them. A worker that dies (killed, out of memory) becomes a ``worker_lost`` status row once its retries
are spent; it never stops the run.

On Ray each video is one task with its stage's resource request (`STAGE_RESOURCES`, clamped to the
largest node so a request never waits for a machine that does not exist) and ``max_retries`` for worker
deaths (the local pool retries the same way); the download limiter lives in one actor. Every node must
see the data root at the same path (a shared filesystem): workers write there by temporary name and
rename, exactly as locally. This module is the only one that imports ray.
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

from curate.download.limiter import DownloadLimiter, Limits
from curate.status import CRASHED, LOST, StageResult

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


def ray_request(want: Resources, largest: dict, gpu_usable: bool) -> tuple[dict, bool]:
    """Ray options (num_cpus, memory in bytes, num_gpus) for `want`, cut down to the `largest` node.

    `largest` holds the biggest ``CPU``, ``memory`` (bytes) and ``GPU`` of any live node; a request above
    it would wait for ever. Returns the options and whether anything was cut (``gpus="auto"`` never is).
    """
    gpus = (1.0 if gpu_usable else 0.0) if want.gpus == "auto" else float(want.gpus)
    memory = want.memory_gb * GiB
    opts = {"num_cpus": min(want.cpus, largest["CPU"]) if largest["CPU"] else want.cpus,
            "memory": int(min(memory, largest["memory"])) if memory and largest["memory"] else int(memory),
            "num_gpus": min(gpus, largest["GPU"])}
    clamped = opts["num_cpus"] < want.cpus or opts["memory"] < int(memory) or (
        opts["num_gpus"] < gpus and want.gpus != "auto")
    return opts, clamped


def lost_row(task: Task, error: str, status: str = LOST) -> StageResult:
    """The row of a task the executor could not get a result for (`LOST` or `CRASHED`)."""
    first = error.strip().splitlines()[0][:500] if error.strip() else "worker lost"
    return {"video_id": task.video_id, "status": status, "error": first, "cached": False}


class _Manager(BaseManager):
    pass


_Manager.register("Limiter", DownloadLimiter)


class LocalExecutor:
    """``jobs`` processes on this machine (jobs=1: in this process).

    A worker process that dies breaks the whole pool, and nothing tells which task killed it; so the
    tasks that had not finished are run again in a fresh pool, up to `retries` times, as Ray would.
    """

    name = "local"

    def __init__(self, jobs: int = 1, limits: Limits | None = None, retries: int = 3) -> None:
        self.jobs = jobs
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
                self._manager.start()
                self._limiter = self._manager.Limiter(self.limits)
        return self._limiter

    def map(self, fn: Callable[[T], StageResult], tasks: Sequence[T], stage: str) -> Iterator[tuple[int, StageResult]]:
        """Yield ``(task index, result)`` as tasks finish (see `Executor.map`)."""
        if self.jobs <= 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                try:
                    result = fn(task)
                except Exception as e:  # fn raised: a bug, reported in the row; the other videos go on
                    result = lost_row(task, f"{type(e).__name__}: {e}", CRASHED)
                yield i, result
            return
        todo, error = list(range(len(tasks))), ""
        for _ in range(self.retries + 1):
            broken = []
            with ProcessPoolExecutor(max_workers=self.jobs) as pool:
                futures = {pool.submit(fn, tasks[i]): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        result = fut.result()
                    except BrokenProcessPool as e:
                        broken.append(i)
                        error = f"worker process died: {type(e).__name__}: {e}"
                        continue
                    except Exception as e:  # fn raised: a bug, reported in the row, not retried
                        result = lost_row(tasks[i], f"{type(e).__name__}: {e}", CRASHED)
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


class RayLimiter:
    """The limiter actor seen through the `DownloadLimiter` methods; picklable into tasks."""

    def __init__(self, actor) -> None:
        self.actor = actor

    def _call(self, method: str, *args):
        import ray

        return ray.get(getattr(self.actor, method).remote(*args))

    def try_acquire(self, holder: str) -> float:
        """0 when `holder` may start now, else the seconds to wait before asking again."""
        return self._call("try_acquire", holder)

    def renew(self, holder: str) -> bool:
        """Keep `holder`'s slot; False when it was lost."""
        return self._call("renew", holder)

    def release(self, holder: str) -> None:
        """Give `holder`'s slot back."""
        self._call("release", holder)

    def pause(self, seconds: float) -> None:
        """Hold every start for `seconds`."""
        self._call("pause", seconds)

    def renew_every(self) -> float:
        """How often a holder must renew, s."""
        return self._call("renew_every")

    def stats(self) -> dict:
        """What the limiter granted this run."""
        return self._call("stats")


class RayExecutor:
    """One Ray task per video; connects to `options.address` or starts a local instance."""

    name = "ray"

    def __init__(self, options: RayOptions, limits: Limits | None = None, gpu_usable: bool | None = None,
                 retries: int = 3, gpu_probe: Callable[[], bool] | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ExecutorError("--executor ray needs Ray: pip install 'kbr[ray]'") from None
        self.options = options
        self.limits = limits or Limits()
        self.retries = retries
        self._owned = not ray.is_initialized()
        if self._owned:
            # address="local" always starts a new instance, even beside a `ray start` cluster or a stale record of one
            kwargs = {"address": options.address} if options.address else {
                "address": "local", "num_cpus": options.num_cpus, "include_dashboard": False}
            try:
                _reachable(options.address)
                ray.init(**kwargs, log_to_driver=False, logging_level="warning", configure_logging=True)
            except Exception as e:  # ConnectionError, a version mismatch with the cluster, ...
                raise ExecutorError(f"--executor ray: cannot start or reach Ray ({options.address or 'local'}): "
                                    f"{type(e).__name__}: {e}".splitlines()[0]) from None
        self.overrides = dict(options.resources)
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        self.largest = {k: max((n.get(k, 0.0) for n in nodes), default=0.0) for k in ("CPU", "memory", "GPU")}
        self.gpu_usable = gpu_usable  # None: ask `gpu_probe`, once, when a stage wants gpus="auto"
        self.gpu_probe = gpu_probe
        self._remote: dict[Callable, object] = {}
        self._limiter = None
        self.clamped: list[str] = []  # stages whose request was cut down to the largest node (warned once)

    def request(self, stage: str) -> dict:
        """Ray task options for one task of `stage`."""
        want = self.overrides.get(stage, STAGE_RESOURCES.get(stage, Resources()))
        if want.gpus == "auto" and self.gpu_usable is None:
            self.gpu_usable = bool(self.gpu_probe and self.gpu_probe())
        opts, clamped = ray_request(want, self.largest, bool(self.gpu_usable))
        if clamped and stage not in self.clamped:
            self.clamped.append(stage)
            console.print(f"[yellow]warning: {stage}: asked for {want}, the largest node has "
                          f"{self.largest}: asking for {opts}")
        return {**opts, "max_retries": self.retries, "retry_exceptions": False}

    def threads(self, stage: str) -> int:
        """Native threads one task of `stage` may use: the CPUs its Ray request asks for."""
        return max(1, int(self.request(stage)["num_cpus"]))

    def limiter(self) -> RayLimiter:
        """The download limiter every worker of this run shares: one actor, started on first use."""
        import ray

        if self._limiter is None:
            actor = ray.remote(DownloadLimiter).options(num_cpus=0, max_restarts=-1)
            self._limiter = RayLimiter(actor.remote(self.limits))
        return self._limiter

    def map(self, fn: Callable[[T], StageResult], tasks: Sequence[T], stage: str) -> Iterator[tuple[int, StageResult]]:
        """Yield ``(task index, result)`` as tasks finish (see `Executor.map`)."""
        import ray

        if fn not in self._remote:
            self._remote[fn] = ray.remote(fn)
        opts = self.request(stage)
        refs = {self._remote[fn].options(**opts, name=f"{stage}:{t.video_id}").remote(t): i
                for i, t in enumerate(tasks)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = refs[ref]
                try:
                    yield i, ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # fn raised: a bug, not retried (retry_exceptions=False)
                    yield i, lost_row(tasks[i], f"{type(e.cause).__name__}: {e.cause}", CRASHED)
                except ray.exceptions.RayError as e:  # the worker died more often than max_retries
                    yield i, lost_row(tasks[i], f"{type(e).__name__}: {e}")

    def close(self) -> None:
        """Kill the limiter actor and shut down the Ray instance this executor started."""
        import ray

        if self._limiter is not None:
            ray.kill(self._limiter.actor)
            self._limiter = None
        if self._owned and ray.is_initialized():
            ray.shutdown()


def _reachable(address: str | None, timeout_s: float = 10.0) -> None:
    """Fail fast on a ``host:port`` nobody listens on (ray.init would retry it for minutes)."""
    import socket

    if not address or address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # let Ray interpret it
    with socket.create_connection((host, int(port)), timeout=timeout_s):
        pass


def make_executor(kind: str, jobs: int, ray_options: RayOptions, limits: Limits, retries: int = 3,
                  gpu_probe: Callable[[], bool] | None = None) -> Executor:
    """The executor a run asked for.

    Args:
        kind: ``local`` or ``ray``.
        jobs: local: processes (1: in this process).
        ray_options: Ray: cluster address, local size, per-stage requests.
        limits: the download budget shared by every worker.
        retries: re-runs of a task whose worker died.
        gpu_probe: Ray: says whether a stage asking for ``gpus="auto"`` can use one (the intrinsics stage
            passes "pycolmap is a CUDA build"); None: never.

    Raises:
        ExecutorError: an unknown `kind`, or Ray cannot start.
    """
    if kind == "local":
        return LocalExecutor(jobs, limits, retries)
    if kind == "ray":
        return RayExecutor(ray_options, limits, retries=retries, gpu_probe=gpu_probe)
    raise ExecutorError(f"--executor {kind!r}: choose local or ray")
