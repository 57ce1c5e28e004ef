"""The download limiter: one token bucket and one set of download slots shared by every worker.

YouTube rate-limits per egress IP, not per process, so the budget must be global: with the local
executor one limiter serves the pool's processes (a multiprocessing manager), with Ray it lives in one
actor (see `curate.executor`). Workers hold it through `slot()`, which asks, sleeps when told to, and
gives the slot back.

Guarantees of `DownloadLimiter` (all times are the limiter's own monotonic clock, so workers on other
machines never compare clocks):

- over any interval of length T, at most ``burst + per_hour * T / 3600`` downloads start;
- at most ``concurrent`` downloads hold a slot at once; a slot whose holder stops renewing it (a killed
  worker) is taken back after ``lease_s``;
- after `pause` (a rate limit or bot check seen by any worker), nobody starts before the pause ends.

A limiter that lives in another process (`LimiterClient`) and goes away (its helper killed) raises
`LimiterGone` from every call: `slot` lets a download that already holds its slot finish, and one that
has not started fails as a status row (`curate.download.fetch`), never a crash of the worker.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """The shared download budget; 0 means unlimited."""

    videos_per_hour: float = 0.0
    burst: int = 1  # downloads that may start at once after an idle spell
    concurrent: int = 4
    lease_s: float = 300.0  # a slot not renewed for this long is free again

    def __post_init__(self) -> None:
        if self.videos_per_hour < 0 or self.burst < 1 or self.concurrent < 0 or self.lease_s <= 0:
            raise ValueError(f"invalid download limits: {self}")


def _locked(method):
    @functools.wraps(method)
    def call(self, *args):
        with self._lock:
            return method(self, *args)

    return call


class DownloadLimiter:
    """Token bucket plus leased slots; thread-safe (the manager's server and this process call it from threads)."""

    def __init__(self, limits: Limits, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self.limits = limits
        self.clock = clock
        self.tokens = float(limits.burst)
        self.stamp = clock()
        self.paused_until = 0.0
        self.leases: dict[str, float] = {}  # holder -> expiry
        self.starts: list[float] = []  # grant times, for the run's statistics and for tests

    def _refill(self, now: float) -> None:
        rate = self.limits.videos_per_hour / 3600.0
        if rate:
            self.tokens = min(float(self.limits.burst), self.tokens + (now - self.stamp) * rate)
        self.stamp = now
        self.leases = {h: t for h, t in self.leases.items() if t > now}

    @_locked
    def try_acquire(self, holder: str) -> float:
        """0.0 when `holder` may start now (it then holds a slot), else the seconds to wait before asking again.

        Every call that returns 0.0 starts one download, so each attempt needs its own `holder` name.
        """
        now = self.clock()
        self._refill(now)
        waits = [self.paused_until - now]
        if self.limits.concurrent and len(self.leases) >= self.limits.concurrent:
            waits.append(min(1.0, min(self.leases.values()) - now))  # poll: a release frees a slot at once
        if self.limits.videos_per_hour and self.tokens < 1.0:
            waits.append((1.0 - self.tokens) * 3600.0 / self.limits.videos_per_hour)
        wait = max(waits)
        if wait > 0:
            return max(wait, 1e-3)
        if self.limits.videos_per_hour:
            self.tokens -= 1.0
        self.leases[holder] = now + self.limits.lease_s
        self.starts.append(now)
        return 0.0

    @_locked
    def renew(self, holder: str) -> bool:
        """Extend `holder`'s slot; False when it had already expired (it keeps downloading regardless)."""
        now = self.clock()
        if self.leases.get(holder, 0.0) <= now:
            return False
        self.leases[holder] = now + self.limits.lease_s
        return True

    @_locked
    def release(self, holder: str) -> None:
        """Give `holder`'s slot back (a no-op when it holds none)."""
        self.leases.pop(holder, None)

    @_locked
    def pause(self, seconds: float) -> None:
        """Nobody starts a download for `seconds` (extends, never shortens, a running pause)."""
        self.paused_until = max(self.paused_until, self.clock() + seconds)

    def renew_every(self) -> float:
        """How often a holder renews its slot: well inside the lease."""
        return min(30.0, self.limits.lease_s / 3)

    @_locked
    def stats(self) -> dict:
        """The grant times so far and how many slots are held now."""
        return {"starts": list(self.starts), "holding": len(self.leases)}


class LimiterGone(RuntimeError):
    """The run's shared limiter cannot be reached any more (its helper process or actor died)."""

    @classmethod
    def after(cls, e: BaseException) -> LimiterGone:
        """The error a handle raises for `e`, the failure of its call to the limiter."""
        return cls(f"the run's download limiter stopped ({type(e).__name__})")


_GONE = (OSError, EOFError, ValueError)  # a refused or broken connection; a closed one (ValueError)


class LimiterCalls:
    """The `DownloadLimiter` methods, each forwarded to ``self._call(name, *args)``.

    The one interface of the handles a worker holds, whatever serves the limiter: a multiprocessing manager
    (`LimiterClient`) or a Ray actor (`curate.ray_executor.RayLimiter`).
    """

    def _call(self, name: str, *args):
        raise NotImplementedError

    def try_acquire(self, holder: str) -> float:
        """See `DownloadLimiter.try_acquire`."""
        return self._call("try_acquire", holder)

    def renew(self, holder: str) -> bool:
        """See `DownloadLimiter.renew`."""
        return self._call("renew", holder)

    def release(self, holder: str) -> None:
        """See `DownloadLimiter.release`."""
        self._call("release", holder)

    def pause(self, seconds: float) -> None:
        """See `DownloadLimiter.pause`."""
        self._call("pause", seconds)

    def renew_every(self) -> float:
        """See `DownloadLimiter.renew_every`."""
        return self._call("renew_every")

    def stats(self) -> dict:
        """See `DownloadLimiter.stats`."""
        return self._call("stats")


class LimiterClient(LimiterCalls):
    """A picklable handle on a `DownloadLimiter` served by a multiprocessing manager (`curate.executor`).

    A manager's own proxy connects to its server as soon as it is unpickled, so a task that carries it into a
    pool worker kills the worker when the server is gone (a traceback, the pool broken, every row lost). This
    handle keeps only the proxy's token and connects on first use, and every call to a server that is gone
    raises `LimiterGone`.
    """

    def __init__(self, proxy) -> None:
        self._token, self._proxy = proxy._token, proxy

    def __getstate__(self) -> dict:
        return {"token": self._token}

    def __setstate__(self, state: dict) -> None:
        self._token, self._proxy = state["token"], None

    def _call(self, name: str, *args):
        from multiprocessing import current_process
        from multiprocessing.managers import AutoProxy

        try:
            if self._proxy is None:  # the worker's own authkey is the run's (inherited from the driver)
                self._proxy = AutoProxy(self._token, "pickle", authkey=current_process().authkey, incref=False)
            return self._proxy._callmethod(name, args)
        except _GONE as e:
            raise LimiterGone.after(e) from None


@contextmanager
def slot(limiter, holder: str, max_sleep_s: float = 5.0) -> Iterator[None]:
    """Hold one download slot of `limiter` (any object with the `DownloadLimiter` methods) for the block.

    Sleeps in steps of at most `max_sleep_s` until granted, then renews the lease from a background
    thread so a long download keeps its slot while a killed worker loses it after ``lease_s``.

    Raises:
        LimiterGone: the limiter went away before the slot was granted (nothing was downloaded). Once the
            slot is held, a limiter that goes away no longer matters: the block runs to its end.
    """
    if limiter is None:
        yield
        return
    while (wait := limiter.try_acquire(holder)) > 0:
        time.sleep(min(wait, max_sleep_s))
    stop = threading.Event()
    try:
        every = limiter.renew_every()
    except LimiterGone:
        every = 30.0  # (each renewal then ends the renewer at once)
    renewer = threading.Thread(target=_renew_until, args=(limiter, holder, stop, every), daemon=True)
    renewer.start()
    try:
        yield
    finally:
        stop.set()
        renewer.join()
        try:
            limiter.release(holder)
        except LimiterGone:  # the slot went with the limiter
            pass


def _renew_until(limiter, holder: str, stop: threading.Event, every: float) -> None:
    while not stop.wait(every):
        try:
            limiter.renew(holder)
        except Exception:  # the limiter went away (driver stopped): the download itself decides what happens
            return
