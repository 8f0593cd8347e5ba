"""A disparity backend in a child process: its memory goes back to the system when it is closed.

torch, its libraries and the network stay mapped in a process that imported them; no `del`,
garbage collection or `malloc_trim` gives them back. `ChildProcessBackend` builds the backend
(`make_backend(BackendConfig)`) in a separate Python process (`python -m
ccnext_core.runtime.isolated <fd>`) that the caller never shares an import with. Requests and
answers are small pickled messages over a socket pair; the two (H, W, 3) uint8 images and the
(H, W) float32 disparity pass through one shared-memory buffer (a memfd, or an unlinked temporary
file where there is none, handed to the child with SCM_RIGHTS and grown when a larger pair comes),
so a pair costs three memory copies and no socket traffic of its size. `close()` ends the process,
so a lifecycle cleanup returns the node to its unconfigured size, and a backend that crashes
(killed for memory, a fault in a native library) takes only the child with it: the pair in flight
fails with BackendProcessError and the next one starts a new child.

Costs: those copies and a socket round trip per pair (see docs/BENCHMARKS.md), and a start-up
that imports torch in the child. POSIX only (the socket is inherited by fd). Errors raised by the
backend in the child (BackendError, CheckpointError, ModelInputError, ...) are raised again in the
caller, with the same class where it pickles.
"""

from __future__ import annotations

import mmap
import os
import pickle
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from ccnext_core.errors import CCNeXtError

from .backend import BackendConfig

_STOP_WAIT_S = 5.0   # a child that has not left this long after "close" is killed
_ALIGN = 64          # bytes; each array in the shared buffer starts on a cache line


def _aligned(nbytes: int) -> int:
    return -(-nbytes // _ALIGN) * _ALIGN


def _layout(left_shape: tuple, right_shape: tuple) -> tuple[int, int, int]:
    """Offsets in the shared buffer of the right image and the disparity, and its size needed (bytes)."""
    right_at = _aligned(int(np.prod(left_shape)))
    disparity_at = right_at + _aligned(int(np.prod(right_shape)))
    return right_at, disparity_at, disparity_at + 4 * int(left_shape[0]) * int(left_shape[1])


def _shared_file(size: int) -> int:
    """A new file descriptor of `size` bytes to map in both processes."""
    if hasattr(os, "memfd_create"):   # Linux: anonymous memory, no file system involved
        fd = os.memfd_create("ccnext-backend-pair", os.MFD_CLOEXEC)
    else:
        fd, path = tempfile.mkstemp(prefix="ccnext-backend-pair-")
        os.unlink(path)
    os.ftruncate(fd, size)
    return fd


class BackendProcessError(CCNeXtError, RuntimeError):
    """The backend's child process could not start, or ended while it held a pair."""


class ChildProcessBackend:
    """The backend of `config`, built and run in a child process; same interface as the backends.

    name, delta_d: those of the backend in the child. compute(left, right): (H, W, 3) uint8 RGB pair
    -> (H, W) float32 disparity px of the left view, > 0 (as the backend returns it).
    disparity_search_range(width): (smallest, largest) px, asked of the child once per width.
    describe(): the child backend's line plus its pid. ``pid``: the child's process id (None once
    closed). ``starts``: how many children have been started (1 + restarts after a crash).
    ``last_compute_s``: seconds the backend itself took in the child for the last pair (the rest of
    a `compute` call is the hand-over).
    Construction raises the backend's own errors (bad weights, unsupported precision) or
    BackendProcessError; it blocks until the child has built the backend (weights loaded).
    """

    def __init__(self, config: BackendConfig) -> None:
        self.config = config
        self._lock = threading.Lock()   # one request and its answer at a time
        self._process: subprocess.Popen | None = None
        self._connection: Connection | None = None
        self._socket: socket.socket | None = None   # the same socket, for passing the buffer's fd
        self._shared: mmap.mmap | None = None
        self._ranges: dict[int, tuple[float, float]] = {}
        self.starts = 0
        self.last_compute_s = float("nan")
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
        self._socket = parent_end
        self._connection = Connection(os.dup(parent_end.fileno()))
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
        if self._socket is not None:
            self._socket.close()
        if self._shared is not None:
            try:
                self._shared.close()
            except BufferError:   # a view of it is still alive: unmapped when that goes
                pass
        self._socket = self._shared = None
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

    def _request(self, message: tuple) -> Any:
        if self._connection is None:   # closed, or lost with the previous pair
            self._start()
        try:
            self._connection.send(message)
        except OSError as err:
            raise self._ended() from err
        return self._answer()

    def _buffer(self, size: int) -> mmap.mmap:
        """The shared buffer, at least `size` bytes; a larger one is made and handed to the child."""
        if self._connection is None:
            self._start()
        if self._shared is None or len(self._shared) < size:
            size = _aligned(size + size // 4)   # room for a slightly larger pair
            fd = _shared_file(size)
            try:
                shared = mmap.mmap(fd, size)
                self._connection.send(("buffer", size))
                socket.send_fds(self._socket, [b"B"], [fd])
            except OSError as err:
                raise self._ended() from err
            finally:
                os.close(fd)
            if self._shared is not None:
                self._shared.close()
            self._shared = shared
        return self._shared

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB pair -> (H, W) float32 disparity px of the left view, computed in the child."""
        right_at, disparity_at, size = _layout(left.shape, right.shape)
        with self._lock:
            shared = self._buffer(size)
            np.ndarray(left.shape, left.dtype, shared, 0)[...] = left
            np.ndarray(right.shape, right.dtype, shared, right_at)[...] = right
            self.last_compute_s = self._request(
                ("compute", left.shape, str(left.dtype), right.shape, str(right.dtype)))
            return np.array(np.ndarray(left.shape[:2], np.float32, shared, disparity_at))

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


def _serve(connection: Connection, sock: socket.socket) -> None:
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
    shared: mmap.mmap | None = None
    try:
        while True:
            message = connection.recv()
            if message[0] == "close":
                return
            if message[0] == "buffer":
                _, fds, _, _ = socket.recv_fds(sock, 1, 1)
                if shared is not None:
                    shared.close()
                shared = mmap.mmap(fds[0], message[1])
                os.close(fds[0])
                continue
            try:
                connection.send(("ok", _answer_to(message, backend, shared)))
            except Exception as err:  # a failed pair is reported to the caller; the child serves on
                _send_error(connection, err)
    finally:
        if shared is not None:
            shared.close()


def _answer_to(message: tuple, backend: Any, shared: mmap.mmap | None) -> Any:
    """Carry out one "compute" (images and disparity in `shared`) or "range" request."""
    if message[0] == "range":
        return tuple(float(v) for v in backend.disparity_search_range(message[1]))
    _, left_shape, left_dtype, right_shape, right_dtype = message
    right_at, disparity_at, _ = _layout(left_shape, right_shape)
    left = np.ndarray(left_shape, left_dtype, shared, 0)
    right = np.ndarray(right_shape, right_dtype, shared, right_at)
    start = time.perf_counter()
    disparity = backend.compute(left, right)
    seconds = time.perf_counter() - start
    expected = tuple(left_shape[:2])
    if disparity.shape != expected:
        raise BackendProcessError(f"backend {backend.name} returned {disparity.shape}, expected {expected}")
    np.ndarray(expected, np.float32, shared, disparity_at)[...] = disparity
    return seconds


def main(argv: list[str]) -> int:
    """Child entry point: serve the backend over the socket whose fd is argv[0] until it closes."""
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when this ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _end_with_parent()
    sock = socket.socket(fileno=int(argv[0]))
    connection = Connection(os.dup(sock.fileno()))
    try:
        _serve(connection, sock)
    except (EOFError, OSError):   # the parent went away
        pass
    finally:
        connection.close()
        sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
