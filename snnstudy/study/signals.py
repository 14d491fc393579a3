"""Ctrl-C, SIGTERM and SIGUSR2 become ``Interrupted`` in the running trial; a second one while cleaning up is refused; a worker dies with its parent."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time

log = logging.getLogger(__name__)


class Interrupted(KeyboardInterrupt):
    """SIGTERM (or Ctrl-C) asked this process to stop: the running trial is failed and re-queued."""


class _Stop:
    """A stop request's state. The first request raises in the main thread; should that raise be
    swallowed (a signal landing inside a ``__del__`` or a library's callback is only printed),
    a watchdog raises it again every second until the clean-up has begun."""

    requested = False
    cleaning = False


def _raise_interrupted(signum, frame):
    if _Stop.cleaning:
        return
    if not _Stop.requested:
        _Stop.requested = True
        threading.Thread(target=_insist, args=(signum,), daemon=True).start()
    raise Interrupted(signal.Signals(signum).name)


def _insist(signum):
    import _thread

    while True:
        time.sleep(1.0)
        if _Stop.cleaning:
            return
        _thread.interrupt_main(signum)


def _quiet_signals():
    """Once the clean-up has begun, further stop requests must not cut it short."""
    _Stop.cleaning = True
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_IGN)


def _stop_on_signals():
    import sys

    default = sys.unraisablehook

    def hook(unraisable):  # a stop request swallowed by a __del__ or callback: the watchdog re-raises it
        if unraisable.exc_type is None or not issubclass(unraisable.exc_type, KeyboardInterrupt):
            default(unraisable)

    sys.unraisablehook = hook
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _raise_interrupted)


def _die_with_parent(parent_pid: int) -> None:
    """A worker whose main process is gone (SIGKILL, OOM) must not go on starting trials: Linux
    sends it SIGTERM then (PR_SET_PDEATHSIG), which fails and re-queues its running trial like a
    Ctrl-C. Elsewhere the worker loop's parent check stops it before its next trial."""
    import ctypes
    import sys

    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # it died before the request took effect
        raise SystemExit(130)
