"""The ``ray`` executor: one Ray task per video, on a local instance or a cluster.

`curate.executor` has the protocol it follows and the local executor. Each video is one task with its stage's
resource request (`STAGE_RESOURCES`, clamped to the largest node so a request never waits for a machine that does
not exist) and ``max_retries`` for worker deaths (the local pool retries the same way); the download limiter lives
in one actor. Every node must see the data root at the same path (a shared filesystem): workers write there by
temporary name and rename, exactly as locally. This module is the only one that imports ray.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from kbr.curate.download.limiter import DownloadLimiter, LimiterCalls, LimiterGone, Limits
from kbr.curate.executor import (
    STAGE_RESOURCES,
    ExecutorError,
    GiB,
    RayOptions,
    Resources,
    T,
    console,
    lost_row,
    raised_row,
)
from kbr.curate.runlog import ffmpeg_log
from kbr.curate.status import StageResult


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


class RayLimiter(LimiterCalls):
    """The limiter actor seen through the `DownloadLimiter` methods; picklable into tasks.

    The actor is restarted when its process dies (``max_restarts=-1``) and a call it was serving is sent again to
    the new one (``max_task_retries``, Ray's at-least-once actor calls): the new limiter starts with no slot held
    and an empty budget. A call that still finds no actor raises `LimiterGone`, as the local client does.
    """

    def __init__(self, actor) -> None:
        self.actor = actor

    def _call(self, method: str, *args):
        import ray

        try:
            return ray.get(getattr(self.actor, method).remote(*args))
        except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError) as e:
            raise LimiterGone.after(e) from None


class RayExecutor:
    """One Ray task per video; connects to `options.address` or starts a local instance."""

    name = "ray"

    def __init__(self, options: RayOptions, limits: Limits | None = None, gpu_usable: bool | None = None,
                 retries: int = 3, gpu_probe: Callable[[], bool] | None = None, log: Path | None = None,
                 verbose: bool = False) -> None:
        try:
            import ray
        except ImportError:
            raise ExecutorError("--executor ray needs Ray: pip install 'kbr[ray]'") from None
        self.options = options
        self.log, self.verbose = log, verbose  # where each task puts FFmpeg's messages (`_logged`)
        self.limits = limits or Limits()
        self.retries = retries
        self._owned = not ray.is_initialized()
        if self._owned:
            # address="local" always starts a new instance, even beside a `ray start` cluster or a stale record of one
            kwargs = {"address": options.address} if options.address else {
                "address": "local", "num_cpus": options.num_cpus, "include_dashboard": False}
            try:
                _reachable(options.address)
                ray.init(**kwargs, log_to_driver=verbose, logging_level="warning", configure_logging=True)
            except Exception as e:  # ConnectionError, a version mismatch with the cluster, ...
                raise ExecutorError(f"--executor ray: cannot start or reach Ray ({options.address or 'local'}): "
                                    f"{type(e).__name__}: {e}".splitlines()[0]) from None
        self.overrides = dict(options.resources)
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        self.largest = {k: max((n.get(k, 0.0) for n in nodes), default=0.0) for k in ("CPU", "memory", "GPU")}
        self.gpu_usable = gpu_usable  # None: ask `gpu_probe`, once, when a stage wants gpus="auto"
        self.gpu_probe = gpu_probe
        self._remote = None  # `_logged` as a Ray remote function, made on first use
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
            actor = ray.remote(DownloadLimiter).options(num_cpus=0, max_restarts=-1, max_task_retries=3)
            self._limiter = RayLimiter(actor.remote(self.limits))
        return self._limiter

    def map(self, fn: Callable[[T], StageResult], tasks: Sequence[T], stage: str) -> Iterator[tuple[int, StageResult]]:
        """Yield ``(task index, result)`` as tasks finish (see `Executor.map`)."""
        import ray

        if self._remote is None:
            self._remote = ray.remote(_logged)
        opts = self.request(stage)
        refs = {self._remote.options(**opts, name=f"{stage}:{t.video_id}").remote(fn, t, self.log, self.verbose): i
                for i, t in enumerate(tasks)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = refs[ref]
                try:
                    yield i, ray.get(ref)
                except ray.exceptions.RayTaskError as e:  # fn raised: a bug, not retried (retry_exceptions=False)
                    yield i, raised_row(tasks[i], e.cause)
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


def _logged(fn: Callable[[T], StageResult], task: T, log: Path | None, verbose: bool) -> StageResult:
    """Run one task in a Ray worker with FFmpeg's messages in the run's log `log` (on stderr when `verbose`).

    A Ray worker is not forked from the run, so it does not inherit the descriptor 2 that `ffmpeg_log` points
    at the log around the run's stages: each task points its own there while it works, and puts it back after.
    With ``-v`` the workers' stderr is sent to the driver's terminal (``log_to_driver``).
    """
    with ffmpeg_log(log, verbose):
        return fn(task)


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
