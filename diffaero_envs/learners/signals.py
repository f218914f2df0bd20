"""Graceful stops: SIGINT and SIGTERM end training at the next iteration boundary.

    with StopRequest() as stop:
        learner.learn(total_steps)     # returns early, between two updates, after a signal
    if stop.requested:
        learner.save("run.pt")         # consistent: the counters match the networks
        raise SystemExit(stop.exit_code)

The first signal only records the request (and prints one line to stderr); the handlers that
were installed before are put back at once, so a second signal acts as usual (Ctrl-C raises
``KeyboardInterrupt``, SIGTERM terminates). Handlers can only be installed from the main thread;
elsewhere the context records nothing. :meth:`Learner.learn` checks the innermost active
request after every update.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any

_ACTIVE: list[StopRequest] = []


class StopRequest:
    """Context manager turning ``signals`` into a request to stop at an iteration boundary.

    Args:
        signals: the signals to catch (default SIGINT and SIGTERM).
        message: printed to stderr after ``received SIGNAME:`` when a signal arrives
            (``None``: nothing).

    """

    def __init__(
        self,
        signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM),
        message: str | None = "stopping after the current iteration (send it again to quit now)",
    ) -> None:
        self.signals = tuple(signals)
        self.message = message
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        """Whether one of the signals arrived."""
        return self.signum is not None

    @property
    def signal_name(self) -> str | None:
        """``"SIGINT"`` / ``"SIGTERM"`` once requested, else ``None``."""
        return None if self.signum is None else signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """The shell's code for a process ended by the signal (``128 + signum``), else 0."""
        return 0 if self.signum is None else 128 + self.signum

    def request(self, signum: int = signal.SIGINT) -> None:
        """Record a stop request as if ``signum`` had arrived (first request wins)."""
        if self.signum is None:
            self.signum = int(signum)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                previous = signal.getsignal(sig)
                self._previous[sig] = signal.SIG_DFL if previous is None else previous
                signal.signal(sig, self._handle)
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            if signal.getsignal(sig) == self._handle:  # leave handlers installed since alone
                signal.signal(sig, previous)
        self._previous.clear()
        _ACTIVE.remove(self)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.request(signum)
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # a second signal acts as it did before
        if self.message:
            print(f"received {self.signal_name}: {self.message}", file=sys.stderr, flush=True)


def active_stop() -> StopRequest | None:
    """The innermost active :class:`StopRequest`, or ``None``."""
    return _ACTIVE[-1] if _ACTIVE else None


def interrupt_guard() -> StopRequest:
    """A request that defers Ctrl-C to the next iteration boundary inside ``learn``.

    Installed only while Python's default SIGINT handler is in place (a custom handler is left
    alone); ``learn`` raises ``KeyboardInterrupt`` at the boundary when it fired.
    """
    default = signal.getsignal(signal.SIGINT) is signal.default_int_handler
    return StopRequest(
        (signal.SIGINT,) if default else (),
        "stopping after the current update (press Ctrl-C again to interrupt at once)",
    )
