"""Stopping a run cleanly: SIGINT (Ctrl-C) and SIGTERM (what SLURM sends before it pre-empts a job).

Inside :func:`stop_on_signals` the first SIGINT or SIGTERM only marks the run (``run.interrupted``); the loop
finishes its step, every process agrees to stop (the flag rides on the step's one collective,
``train.trainer.train_step``), ``last.pt`` is saved and ``fit`` returns with ``interrupted`` set, so the same
command resumes exactly. A second Ctrl-C stops at once (``KeyboardInterrupt``), losing the step in progress only.
Loader workers ignore both signals (``train.loader``); they end with the main process.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_on_signals(run: Any) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM set ``run.interrupted`` to the signal's name instead of killing the process.

    Only the main thread can take signals; elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if run.interrupted is not None and signum == signal.SIGINT:  # the second Ctrl-C: stop now
            raise KeyboardInterrupt
        run.interrupted = name
        print(f"\n{name}: stopping after this step and saving last.pt (Ctrl-C again stops at once)",
              file=sys.stderr, flush=True)

    previous = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def ignore_signals() -> None:
    """Ignore SIGINT and SIGTERM (loader workers: the main process decides when a run stops)."""
    for s in SIGNALS:
        signal.signal(s, signal.SIG_IGN)
