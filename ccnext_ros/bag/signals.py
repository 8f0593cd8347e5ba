"""SIGINT / SIGTERM for the `ccnext-bag` tools: stop at the next message, close the output, exit 128 + N.

The first signal only sets a flag that the tools' loops poll (between messages, in short sleeps),
so an output bag is always closed at a message boundary and stays readable. A second signal
raises ``KeyboardInterrupt`` for a tool stuck somewhere that does not poll. Handlers are installed
explicitly: a process started with SIGINT ignored (``nohup``, a shell background job) still stops
on SIGINT, and rclpy's own handlers (which invalidate the context under a running publisher) are
not used.
"""

from __future__ import annotations

import signal
import time
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """Set by SIGINT / SIGTERM once ``install`` ran; ``signum`` is the first signal received.

    ``at_once``: raise ``KeyboardInterrupt`` on the first signal already (tools that write nothing).
    """

    def __init__(self, at_once: bool = False) -> None:
        self.signum: int | None = None
        self.at_once = at_once
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def exit_code(self) -> int:
        """128 + signal number (130 for SIGINT, 143 for SIGTERM), the shell convention."""
        return 128 + (self.signum or 0)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def request(self, signum: int, frame: FrameType | None = None) -> None:
        stopping = self.signum is not None
        self.signum = self.signum or signum
        if stopping or self.at_once:
            raise KeyboardInterrupt

    def install(self) -> StopRequest:
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self.request)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def sleep(self, seconds: float, step_s: float = 0.05) -> bool:
        """Sleep up to ``seconds`` in short steps; returns False (early) once a stop is requested."""
        deadline = time.monotonic() + max(seconds, 0.0)
        while not self.requested:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return True
            time.sleep(min(remaining, step_s))
        return False

