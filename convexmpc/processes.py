"""Child processes that die with their parent: the process pools the toolkit starts.

A worker of :class:`concurrent.futures.ProcessPoolExecutor` outlives its parent when the
parent is killed (SIGKILL, the OOM killer): nothing tells it to stop, so it keeps its
memory (hundreds of MB for a training worker) and, through it, the multiprocessing
resource tracker stays alive too.  :func:`process_pool` gives every worker an initializer
(:func:`die_with_parent`) that

- on Linux, asks the kernel to send the worker SIGKILL when its parent dies
  (``prctl(PR_SET_PDEATHSIG, SIGKILL)``, see ``man 2 prctl``), and
- everywhere, starts a daemon thread that ends the worker (``os._exit``) as soon as its
  parent process id changes (the portable fallback, within :data:`WATCH_PERIOD` seconds).

Once the workers are gone the resource tracker reads end-of-file on its pipe and exits
by itself.  The workers are started with ``spawn`` (no copy of the parent's threads and
locks), so scripts need the usual ``if __name__ == "__main__":`` guard.

The kernel's death signal follows the *thread* that started a worker (``man 2 prctl``):
create and use a pool from one thread, which stays alive while the pool is in use (the
toolkit's pools live inside one call: :func:`nn.architecture_sweep.sweep`, :func:`convexmpc.study.scenarios.run_faults`).

Dask: the worker processes of a ``distributed.LocalCluster`` are watched by Dask itself
(each holds a pipe to its nanny and exits when the pipe closes); the toolkit starts no
Dask cluster of its own, it connects to one (``address``).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from convexmpc.errors import ConfigurationError

__all__ = ["WATCH_PERIOD", "die_with_parent", "process_pool"]

#: Seconds between two checks of the parent process id by a worker's watchdog thread.
WATCH_PERIOD = 0.5

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _kernel_death_signal() -> bool:
    """Ask Linux to SIGKILL this process when its parent dies; False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)) == 0
    except (OSError, AttributeError):  # pragma: no cover - no libc prctl
        return False


def _watch(parent: int, period: float) -> None:
    while True:
        time.sleep(period)
        if os.getppid() != parent:
            os._exit(1)  # the parent is gone: no clean-up to run, nobody to report to


def die_with_parent(parent: int, period: float = WATCH_PERIOD) -> None:
    """End this process when the process ``parent`` ends (call it first thing in a child process).

    Parameters
    ----------
    parent
        The parent's process id, as the parent saw it (``os.getpid()`` there).
    period
        Seconds between the watchdog thread's checks.
    """
    _kernel_death_signal()
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent, period), name="convexmpc-parent-watch", daemon=True).start()


def _initialize(parent: int, period: float, initializer: Callable[..., object] | None, initargs: tuple[Any, ...]) -> None:
    """The initializer of a :func:`process_pool` worker (module level, so that it pickles)."""
    die_with_parent(parent, period)
    if initializer is not None:
        initializer(*initargs)


def process_pool(
    max_workers: int,
    *,
    initializer: Callable[..., object] | None = None,
    initargs: tuple[Any, ...] = (),
    period: float = WATCH_PERIOD,
) -> ProcessPoolExecutor:
    """A ``spawn`` :class:`ProcessPoolExecutor` whose workers die with this process (see the module docstring).

    Parameters
    ----------
    max_workers
        Worker processes, >= 1.
    initializer, initargs
        Run in each worker after the parent watch is set up.
    period
        Seconds between a worker's checks of its parent.

    Raises
    ------
    ConfigurationError
        If ``max_workers`` is not an integer >= 1.
    """
    if isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1:
        raise ConfigurationError(f"max_workers: expected an integer >= 1, got {max_workers!r}")
    if not period > 0:
        raise ConfigurationError(f"period: expected a positive number of seconds, got {period!r}")
    return ProcessPoolExecutor(
        max_workers=max_workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_initialize,
        initargs=(os.getpid(), float(period), initializer, tuple(initargs)),
    )
