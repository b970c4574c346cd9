"""Progress bars for the long commands (generate, train, eval), one policy for all of them.

On a terminal the bar redraws at most once a second. When stderr is a file or a pipe (`nohup
langtable train ... > log 2>&1 &`) it redraws once a minute, so a 26,000-step run leaves a
log of a few hundred lines rather than megabytes of carriage returns.
"""

from __future__ import annotations

import sys

TERMINAL_INTERVAL_S = 1.0
LOG_INTERVAL_S = 60.0


def redraw_interval(stream=None) -> float:
    """Seconds between redraws for a bar written to `stream` (default sys.stderr)."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return TERMINAL_INTERVAL_S if isatty is not None and isatty() else LOG_INTERVAL_S


def progress_bar(total: int, desc: str, enabled: bool = True, **kw):
    """A tqdm bar over `total` items, off when not `enabled`; kw go to tqdm (unit, initial, ...)."""
    from tqdm import tqdm

    interval = redraw_interval()
    # tqdm's monitor thread forces a redraw after maxinterval (10 s) without one: lift it too
    return tqdm(total=total, desc=desc, disable=not enabled, mininterval=interval,
                maxinterval=max(10.0, interval), **kw)


def no_process_lock() -> None:
    """In a spawned worker process: give tqdm a thread lock instead of the multiprocessing one
    it makes on its first bar (even a disabled one). A worker terminated on Ctrl-C cannot
    release that semaphore, and Python's resource tracker then warns of it as leaked at
    shutdown. A lock made in a spawned child is shared with no other process, so it guarded
    nothing across processes anyway; the parent's bars keep tqdm's default lock."""
    import threading

    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())
