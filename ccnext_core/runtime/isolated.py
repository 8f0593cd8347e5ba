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

Liveness: every answer is awaited against a deadline (`ComputeDeadline`): loading and the first pair
after a start get the start-up deadline (STARTUP_DEADLINE_S), later pairs max(STALL_FLOOR_S,
STALL_FACTOR x the 95th percentile of the last pairs' compute times), and a child the kernel shows
stopped (SIGSTOP, state T) for _STOPPED_GRACE_S is stalled at once. A stalled child is SIGKILLed
(SIGTERM would wait for a SIGCONT) and BackendStalledError raised; the next pair starts a new one.
The child ends when the node does through a pipe it watches (EOF when the parent is gone) and
PR_SET_PDEATHSIG (which also ends a stopped child, whose watch cannot run): that signal follows the
*thread* that started the child, so every child is started from one thread that lives as long as the
process (`_spawn`), never from the node's worker thread, which ends at every deactivate. A child that
SIGKILL does not end at once (frozen by a cgroup freezer, in uninterruptible sleep: the signal waits
until it leaves the kernel) is waited for _KILL_WAIT_S only, then left to die when it can.

Costs: those copies and a socket round trip per pair (see docs/BENCHMARKS.md), and a start-up
that imports torch in the child. POSIX only (the socket is inherited by fd). Errors raised by the
backend in the child (BackendError, CheckpointError, ModelInputError, ...) are raised again in the
caller, with the same class where it pickles.
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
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
_KILL_WAIT_S = 1.0   # a killed child still there after this is frozen or in uninterruptible sleep
_ALIGN = 64          # bytes; each array in the shared buffer starts on a cache line

# The watchdog's deadline (ComputeDeadline). Loading torch and the weights takes seconds, much more
# on a loaded machine, so loading and the first pair after a start get STARTUP_DEADLINE_S; after that
# a pair may take STALL_FACTOR times the 95th percentile of the last _HISTORY pairs, never less than
# STALL_FLOOR_S (a busy machine, a page-in, the garbage collector).
STARTUP_DEADLINE_S = 120.0
STALL_FLOOR_S = 5.0
STALL_FACTOR = 10.0
_HISTORY = 50
_POLL_S = 0.2            # how often a wait for the child looks at its state
_STOPPED_GRACE_S = 1.0   # a child stopped (SIGSTOP, state T) this long computes nothing: stalled


class ComputeDeadline:
    """How long one backend answer may take (s), from the compute times it has measured.

    seconds(): `startup_s` until a pair has been recorded since the last reset() (loading, the first
    pair: lazy initialisation); then max(floor_s, factor x the 95th percentile of the last `kept`
    compute times). record(seconds) adds one pair's compute time; reset() for a new backend.
    Safe to read from another thread than the one recording.
    """

    def __init__(self, floor_s: float = STALL_FLOOR_S, factor: float = STALL_FACTOR,
                 startup_s: float = STARTUP_DEADLINE_S, kept: int = _HISTORY) -> None:
        self.floor_s, self.factor, self.startup_s = float(floor_s), float(factor), float(startup_s)
        self._times: collections.deque[float] = collections.deque(maxlen=kept)

    def record(self, seconds: float) -> None:
        if math.isfinite(seconds) and seconds >= 0:
            self._times.append(float(seconds))

    def reset(self) -> None:
        self._times.clear()

    @property
    def started(self) -> bool:
        """A pair has been recorded since the last reset (the start-up deadline is over)."""
        return bool(self._times)

    def percentile_s(self) -> float | None:
        """95th percentile of the recorded compute times (s); None before the first."""
        times = sorted(self._times)
        if not times:
            return None
        return times[min(len(times) - 1, math.ceil(0.95 * len(times)) - 1)]

    def seconds(self) -> float:
        high = self.percentile_s()
        if high is None:
            return self.startup_s
        return max(self.floor_s, self.factor * high)

    def describe(self) -> str:
        """The deadline and where it comes from, for a warning."""
        high = self.percentile_s()
        if high is None:
            return f"start-up deadline {self.startup_s:.0f} s"
        return (f"deadline {self.seconds():.1f} s: {self.factor:g} x {high:.3f} s (95th percentile of the "
                f"last {len(self._times)} pairs), at least {self.floor_s:g} s")


def process_stopped(pid: int | None) -> bool:
    """Linux: the process is stopped by a signal (state T in /proc/<pid>/stat); False elsewhere."""
    if pid is None:
        return False
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            return stat.read().rsplit(b")", 1)[1].split()[0] == b"T"
    except (OSError, IndexError):
        return False


_spawner: concurrent.futures.ThreadPoolExecutor | None = None
_spawner_pid = 0   # the process the spawner's thread runs in: a fork has no such thread
_spawner_lock = threading.Lock()


def _spawn(command: list[str], pass_fds: tuple[int, ...]) -> subprocess.Popen:
    """Popen(command) from one thread that lives as long as this process: the child's PR_SET_PDEATHSIG
    follows the thread that started it, so a restart from a worker thread would lose it when that
    thread ends (and a stopped child cannot run its pipe watch: it would outlive a killed parent)."""
    global _spawner, _spawner_pid
    with _spawner_lock:
        if _spawner is None or _spawner_pid != os.getpid():
            _spawner = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="ccnext-backend-spawner")
            _spawner_pid = os.getpid()
    return _spawner.submit(subprocess.Popen, command, pass_fds=pass_fds, stdin=subprocess.DEVNULL,
                           close_fds=True).result()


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


class BackendStalledError(BackendProcessError, TimeoutError):
    """A backend did not answer within its deadline (stuck, or stopped by a signal)."""


class ChildProcessBackend:
    """The backend of `config`, built and run in a child process; same interface as the backends.

    name, delta_d: those of the backend in the child. compute(left, right): (H, W, 3) uint8 RGB pair
    -> (H, W) float32 disparity px of the left view, > 0 (as the backend returns it).
    disparity_search_range(width): (smallest, largest) px, asked of the child once per width.
    describe(): the child backend's line plus its pid. ``pid``: the child's process id (None once
    closed). ``starts``: how many children have been started (1 + restarts after a crash).
    ``last_compute_s``: seconds the backend itself took in the child for the last pair (the rest of
    a `compute` call is the hand-over). ``deadline``: the ComputeDeadline every answer is awaited
    against (give one to change its floor, factor or start-up time); ``watchdog`` True says so.
    Construction raises the backend's own errors (bad weights, unsupported precision),
    BackendStalledError (loading stuck or stopped) or BackendProcessError; it blocks until the
    child has built the backend (weights loaded). cancel() kills the child from another thread.
    """

    watchdog = True   # the node's own stall watch leaves this backend to its deadline

    def __init__(self, config: BackendConfig, deadline: ComputeDeadline | None = None) -> None:
        self.config = config
        self.deadline = deadline if deadline is not None else ComputeDeadline()
        self._lock = threading.Lock()   # one request and its answer at a time
        self._close_lock = threading.RLock()   # close() may come from another thread than a request
        self._process: subprocess.Popen | None = None
        self._connection: Connection | None = None
        self._socket: socket.socket | None = None   # the same socket, for passing the buffer's fd
        self._alive_pipe: int | None = None   # write end; the child ends when it closes (we died)
        self._shared: mmap.mmap | None = None
        self._ranges: dict[int, tuple[float, float]] = {}
        self._loading = False
        self._cancelled = False   # cancel() killed the child of this start
        self.starts = 0
        self.last_compute_s = float("nan")
        self._start()

    # the child's life ---------------------------------------------------------------------
    def _command(self, socket_fd: int, alive_fd: int) -> list[str]:
        """The child's command line (a test may run another entry point)."""
        # PR_SET_PDEATHSIG: _spawn starts every child from a thread that lives as long as the process.
        return [sys.executable, "-m", __name__, str(socket_fd), str(alive_fd), "pdeathsig"]

    def _start(self) -> None:
        parent_end, child_end = socket.socketpair()
        alive_read, alive_write = os.pipe()
        try:
            self._process = _spawn(self._command(child_end.fileno(), alive_read),
                                   (child_end.fileno(), alive_read))
        except OSError as err:
            parent_end.close()
            os.close(alive_write)
            raise BackendProcessError(f"cannot start the backend process: {err}") from err
        finally:
            child_end.close()
            os.close(alive_read)
        self._socket = parent_end
        self._alive_pipe = alive_write
        self._connection = Connection(os.dup(parent_end.fileno()))
        self.starts += 1
        self._cancelled = False
        self.deadline.reset()   # a new backend: loading and its first pair are a start-up
        self._loading = True
        try:
            self._connection.send(self.config)
            self.name, self.delta_d, self._describe = self._answer()
        except BaseException:
            self.close()
            raise
        finally:
            self._loading = False

    @property
    def pid(self) -> int | None:
        process = self._process
        return None if process is None else process.pid

    def cancel(self) -> None:
        """Kill the child now (any thread): the request in flight fails, the next pair starts a new one."""
        process = self._process
        if process is not None and process.poll() is None:
            self._cancelled = True
            process.kill()

    def close(self) -> None:
        """End the child (asked first, killed after a few seconds, at once if stopped); safe to call twice.

        Never waits more than _STOP_WAIT_S + _KILL_WAIT_S: a child that SIGKILL does not end at once
        (frozen, in uninterruptible sleep) is left to die when it can."""
        with self._close_lock:
            self._close()

    def _close(self) -> bool:
        """close(); True when the child has ended (or there was none)."""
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
        ended = True
        if process is not None:
            if self._loading or self._cancelled or process_stopped(process.pid):   # would not read "close"
                process.kill()
            try:
                process.wait(timeout=_KILL_WAIT_S if self._loading or self._cancelled else _STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                try:
                    process.wait(timeout=_KILL_WAIT_S)
                except subprocess.TimeoutExpired:   # SIGKILL pending (frozen, uninterruptible sleep)
                    ended = False
        if self._alive_pipe is not None:   # closed: the child's watch ends it once it runs again
            os.close(self._alive_pipe)
            self._alive_pipe = None
        return ended

    def __del__(self) -> None:
        if getattr(self, "_process", None) is not None:
            self.close()

    # requests -----------------------------------------------------------------------------
    def _answer(self) -> Any:
        """The child's answer to the last request within the deadline; raises what the child raised."""
        connection = self._connection
        if connection is None:   # closed by another thread (a shutdown) meanwhile
            raise self._ended()
        self._wait_for_answer(connection)
        try:
            kind, value = connection.recv()
        except (EOFError, OSError) as err:
            raise self._ended() from err
        if kind == "error":
            raise _exception_from(value)
        return value

    def _wait_for_answer(self, connection: Connection) -> None:
        """Return once an answer (or the end of the child) can be read; BackendStalledError when the
        deadline passes or the child stays stopped, the child killed."""
        start = time.monotonic()
        limit = self.deadline.seconds()
        stopped_since = None
        while True:
            try:
                if connection.poll(_POLL_S):
                    return
            except (EOFError, OSError):   # closed: recv reports the end
                return
            if self._cancelled:   # killed by cancel(): a frozen child keeps its socket open until it dies
                raise self._ended()
            now = time.monotonic()
            stopped = process_stopped(self.pid)
            stopped_since = (stopped_since or now) if stopped else None
            if stopped_since is not None and now - stopped_since >= _STOPPED_GRACE_S:
                why = f"is stopped (state T, e.g. SIGSTOP) for {now - stopped_since:.1f} s"
            elif now - start >= limit:
                why = f"did not answer for {now - start:.1f} s ({self.deadline.describe()})"
            else:
                continue
            raise self._stalled(why)

    def _stalled(self, why: str) -> BackendStalledError:
        """Kill a stuck child (SIGKILL: a stopped one gets no SIGTERM before SIGCONT); the error to raise."""
        pid, loading = self.pid, self._loading
        self.cancel()
        with self._close_lock:
            ended = self._close()
        what = "while loading the backend" if loading else "with a pair"
        killed = "killed" if ended else (f"SIGKILL sent, but it has not ended after {_KILL_WAIT_S:g} s "
                                         "(frozen, or in uninterruptible sleep: it ends when it runs again)")
        advice = "" if loading and self.starts == 1 else ", a new one starts with the next pair"
        return BackendStalledError(f"the backend process {pid} {why} {what}; {killed}{advice}")

    def _ended(self) -> BackendProcessError:
        """The error for a child that is gone; the next request starts a new one."""
        process, loading = self._process, self._loading
        self.close()   # waits for the child (killing it if it hangs)
        code = process.returncode if process is not None else None
        how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        if code is None and process is not None:   # killed, SIGKILL still pending
            how = "killed; not ended yet: frozen, or in uninterruptible sleep"
        if loading and self.starts == 1:   # the constructor fails: there is no next pair to promise
            return BackendProcessError(f"the backend process ended while loading the backend ({how})")
        if loading:
            return BackendProcessError(f"the backend process ended while loading the backend ({how}); "
                                       "the next pair tries again")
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
        """(H, W, 3) uint8 RGB pair -> (H, W) float32 disparity px of the left view, computed in the child.

        BackendStalledError when the child does not answer within `deadline` (it is killed)."""
        right_at, disparity_at, size = _layout(left.shape, right.shape)
        with self._lock:
            shared = self._buffer(size)
            np.ndarray(left.shape, left.dtype, shared, 0)[...] = left
            np.ndarray(right.shape, right.dtype, shared, right_at)[...] = right
            self.last_compute_s = self._request(
                ("compute", left.shape, str(left.dtype), right.shape, str(right.dtype)))
            self.deadline.record(self.last_compute_s)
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
def _end_with_parent(alive_fd: int | None, pdeathsig: bool) -> None:
    """End this process when the parent dies, even in the middle of a pair.

    `alive_fd`: the read end of a pipe only the parent holds open; a thread waits for its EOF (the
    parent is gone, whichever of its threads started us). `pdeathsig`: also ask the kernel
    (PR_SET_PDEATHSIG, Linux), which acts even while this process is stuck in native code but
    follows the parent *thread* that started us: the parent asks for it only from its main thread.
    """
    if alive_fd is not None:
        def watch() -> None:
            try:
                while os.read(alive_fd, 1):
                    pass
            except OSError:
                pass
            os._exit(0)   # the parent is gone: nobody is left to answer
        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if not pdeathsig:
        return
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
    """Child entry point: serve the backend over the socket whose fd is argv[0] until it closes.

    argv[1] (optional): the fd of the pipe whose EOF says the parent is gone; argv[2]: "pdeathsig"
    to also set PR_SET_PDEATHSIG (the default without argv[1]), "-" not to."""
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when this ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    alive_fd = int(argv[1]) if len(argv) > 1 else None
    _end_with_parent(alive_fd, len(argv) < 3 or argv[2] == "pdeathsig")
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
