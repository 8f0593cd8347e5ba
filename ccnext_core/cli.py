"""Small pieces the command-line tools share (ccnext-bench, ccnext-export, the GPU check, the bag tools)."""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

_Main = TypeVar("_Main", bound=Callable[..., Any])


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """"640x192,1280x384" -> [(640, 192), (1280, 384)] as (width, height); ValueError naming the bad item."""
    sizes = []
    for item in text.split(","):
        try:
            width, height = (int(v) for v in item.lower().split("x"))
        except ValueError as err:
            raise ValueError(f"size {item!r} is not WIDTHxHEIGHT") from err
        sizes.append((width, height))
    return sizes


def printable(text: object, limit: int = 200) -> str:
    """`text` safe for a terminal: control characters and non-printables escaped, at most `limit` characters.

    For every string that comes from a file (topic names, types, metadata, paths inside a bag) before a
    tool prints it: an escape sequence in a bag must not reach the user's terminal as such, and a huge
    value is cut (with its length said) instead of flooding it.
    """
    s = text if isinstance(text, str) else str(text)
    cut = len(s) > limit
    s = s[:limit]
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return f"{out}... ({len(text) if isinstance(text, str) else '?'} characters)" if cut else out


class _ClosedPipeGuard:
    """A text stream (stdout or stderr) whose reader may go away (``tool | head``): the first EPIPE
    points the stream's descriptor at /dev/null, so the rest of the output, and the interpreter's last
    flush at exit, go nowhere instead of ending in ``BrokenPipeError``. Everything else is the stream's."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream

    def _closed(self) -> None:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, self._stream.fileno())
        finally:
            os.close(devnull)
        try:   # what the buffer still holds now goes to /dev/null too
            self._stream.flush()
        except OSError:
            pass

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._closed()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._closed()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def quiet_closed_pipe(main: _Main) -> _Main:
    """A console script's ``main`` for which a reader that closes the pipe early (``ccnext-bag info BAG |
    head -1``) is a normal end: no ``error:`` line, no traceback, and the exit code the tool gives its
    own work (0 for a listing), also under ``set -o pipefail``. SIGPIPE is not made fatal instead: the
    tools' own pipes and sockets (worker processes, Ray) must keep raising EPIPE, not kill the tool."""

    @functools.wraps(main)
    def run(*args: Any, **kwargs: Any) -> Any:
        saved = sys.stdout, sys.stderr
        sys.stdout = _ClosedPipeGuard(sys.stdout) if sys.stdout is not None else None
        sys.stderr = _ClosedPipeGuard(sys.stderr) if sys.stderr is not None else None
        try:
            return main(*args, **kwargs)
        finally:
            sys.stdout, sys.stderr = saved
            for stream in saved:   # the last flush here, while EPIPE is still caught
                if stream is not None:
                    _ClosedPipeGuard(stream).flush()

    return run  # type: ignore[return-value]
