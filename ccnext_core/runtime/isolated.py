"""A disparity backend in a child process: its memory goes back to the system when it is closed.

torch, its libraries and the network stay mapped in a process that imported them; no `del`,
garbage collection or `malloc_trim` gives them back. `ChildProcessBackend` builds the backend
(`make_backend(BackendConfig)`) in a separate Python process (`python -m
ccnext_core.runtime.isolated <fd>`) that the caller never shares an import with, and forwards
`compute` over a socket pair: two (H, W, 3) uint8 images out, one (H, W) float32 disparity back,
raw bytes after a small pickled header. `close()` ends the process, so a lifecycle cleanup returns
the node to its unconfigured size, and a backend that crashes (killed for memory, a fault in a
native library) takes only the child with it: the pair in flight fails with BackendProcessError and
the next one starts a new child.

Costs: one copy of each image and of the disparity through the socket per pair (a few ms at
KITTI size, see docs/BENCHMARKS.md), and a start-up that imports torch in the child. Errors raised
by the backend in the child (BackendError, CheckpointError, ModelInputError, ...) are raised again
in the caller, with the same class where it pickles.
"""

from __future__ import annotations

import pickle
import signal
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from ccnext_core.errors import CCNeXtError

from .backend import BackendConfig

_STOP_WAIT_S = 5.0   # a child that has not left this long after "close" is killed


class BackendProcessError(CCNeXtError, RuntimeError):
    """The backend's child process could not start, or ended while it held a pair."""


class ChildProcessBackend:
    """The backend of `config`, built and run in a child process; same interface as the backends.

    name, delta_d: those of the backend in the child. compute(left, right): (H, W, 3) uint8 RGB pair
    -> (H, W) float32 disparity px of the left view, > 0 (as the backend returns it).
    disparity_search_range(width): (smallest, largest) px, asked of the child once per width.
    describe(): the child backend's line plus its pid. ``pid``: the child's process id (None once
    closed). ``starts``: how many children have been started (1 + restarts after a crash).
    Construction raises the backend's own errors (bad weights, unsupported precision) or
    BackendProcessError; it blocks until the child has built the backend (weights loaded).
    """

    def __init__(self, config: BackendConfig) -> None:
        self.config = config
        self._lock = threading.Lock()   # one request and its answer at a time
        self._process: subprocess.Popen | None = None
        self._connection: Connection | None = None
        self._ranges: dict[int, tuple[float, float]] = {}
        self.starts = 0
        self._start()

    # the child's life ---------------------------------------------------------------------
    def _start(self) -> None:
        parent_end, child_end = socket.socketpair()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", __name__, str(child_end.fileno())],
                pass_fds=(child_end.fileno(),), stdin=subprocess.DEVNULL, close_fds=True)
        except OSError as err:
            parent_end.close()
            raise BackendProcessError(f"cannot start the backend process: {err}") from err
        finally:
            child_end.close()
        self._connection = Connection(parent_end.detach())
        self.starts += 1
        try:
            self._connection.send(self.config)
            self.name, self.delta_d, self._describe = self._answer()
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def close(self) -> None:
        """End the child (asked first, killed after a few seconds); safe to call twice."""
        connection, process = self._connection, self._process
        self._connection, self._process = None, None
        if connection is not None:
            try:
                connection.send(("close",))
            except OSError:   # the child is gone already
                pass
            connection.close()
        if process is not None:
            try:
                process.wait(timeout=_STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

    def __del__(self) -> None:
        if getattr(self, "_process", None) is not None:
            self.close()

    # requests -----------------------------------------------------------------------------
    def _answer(self) -> Any:
        """The child's answer to the last request; raises what the child raised."""
        try:
            kind, value = self._connection.recv()
        except (EOFError, OSError) as err:
            raise self._ended() from err
        if kind == "error":
            raise _exception_from(value)
        return value

    def _ended(self) -> BackendProcessError:
        """The error for a child that is gone; the next request starts a new one."""
        process = self._process
        self.close()   # waits for the child (killing it if it hangs)
        code = process.returncode if process is not None else None
        how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return BackendProcessError(f"the backend process ended ({how}); a new one starts with the next pair")

    def _request(self, message: tuple, *payload: np.ndarray) -> Any:
        if self._connection is None:   # closed, or lost with the previous pair
            self._start()
        try:
            self._connection.send(message)
            for array in payload:   # flat: Connection sizes a buffer by its first dimension
                self._connection.send_bytes(array.reshape(-1))
        except OSError as err:
            raise self._ended() from err
        return self._answer()

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB pair -> (H, W) float32 disparity px of the left view, computed in the child."""
        left, right = np.ascontiguousarray(left), np.ascontiguousarray(right)
        with self._lock:
            shape = self._request(("compute", left.shape, str(left.dtype), right.shape, str(right.dtype)),
                                  left, right)
            disparity = np.empty(shape, np.float32)
            try:
                self._connection.recv_bytes_into(disparity.reshape(-1))
            except (EOFError, OSError) as err:
                raise self._ended() from err
        return disparity

    def disparity_search_range(self, width: int) -> tuple[float, float]:
        """(smallest, largest) disparity px the backend can produce for images `width` px wide."""
        with self._lock:
            if width not in self._ranges:
                self._ranges[width] = tuple(self._request(("range", int(width))))
            return self._ranges[width]

    def describe(self) -> str:
        return f"{self._describe}; in child process {self.pid}"


def _exception_from(value: Any) -> BaseException:
    """The child's exception object (pickled) or, if it did not pickle, a BackendProcessError."""
    if isinstance(value, BaseException):
        return value
    return BackendProcessError(str(value))


# the child ---------------------------------------------------------------------------------
def _end_with_parent() -> None:
    """Linux: the kernel kills this process when its parent dies, even in the middle of a pair."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):   # not Linux: the closed socket ends it at the next request
        pass


def _send_error(connection: Connection, err: BaseException) -> None:
    try:
        pickle.dumps(err)
        connection.send(("error", err))
    except (pickle.PicklingError, TypeError, AttributeError):
        connection.send(("error", f"{type(err).__name__}: {err}"))


def _serve(connection: Connection) -> None:
    from .backend import make_backend

    config = connection.recv()
    try:
        backend = make_backend(config)
    except Exception as err:  # every build failure is the caller's to report
        _send_error(connection, err)
        return
    describe = getattr(backend, "describe", None)
    connection.send(("ok", (backend.name, float(getattr(backend, "delta_d", 1.0 / 16.0)),
                            describe() if describe else backend.name)))
    while True:
        message = connection.recv()
        if message[0] == "close":
            return
        try:
            if message[0] == "compute":
                _, left_shape, left_dtype, right_shape, right_dtype = message
                left, right = np.empty(left_shape, left_dtype), np.empty(right_shape, right_dtype)
                for image in (left, right):   # into writable arrays (torch warns on read-only ones)
                    connection.recv_bytes_into(image.reshape(-1))
                disparity = np.ascontiguousarray(backend.compute(left, right), dtype=np.float32)
                connection.send(("ok", disparity.shape))
                connection.send_bytes(disparity.reshape(-1))
            elif message[0] == "range":
                connection.send(("ok", tuple(float(v) for v in backend.disparity_search_range(message[1]))))
        except Exception as err:  # a failed pair is reported to the caller; the child serves on
            _send_error(connection, err)


def main(argv: list[str]) -> int:
    """Child entry point: serve the backend over the socket whose fd is argv[0] until it closes."""
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when this ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _end_with_parent()
    connection = Connection(int(argv[0]))
    try:
        _serve(connection)
    except (EOFError, OSError):   # the parent went away
        pass
    finally:
        connection.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
