"""Ray backend of `ccnext-bag process --ray [ADDRESS]`: each bag (or time range) is a Ray task.

The settings (every parameter value) and the weights' bytes are put into Ray's object store once;
each task gets the two references, so a worker node receives them once and keeps the weights in a
file of its own (``<tmp>/ccnext-weights-<sha256>/<name>``, reused by later tasks and runs), and a
worker process builds its backend once (``fleet._BACKENDS``). Results and errors come back to the
driver as ``TaskResult``s; workers write only their own output folders (OUT_DIR must be on storage
every node sees), the driver merges, renames and writes the manifest.

Address: None starts a local instance (``num_cpus`` CPUs) bound to 127.0.0.1 only; ``auto`` joins
the cluster of ``ray start`` on this machine; ``ray://host:10001`` goes through Ray Client; a
``host:port`` is a GCS address. ``ray`` is optional: ``RayUnavailable`` names the package.

Reaching Ray ends within ``CONNECT_DEADLINE_S``: a ``host:port`` is first tried with a plain TCP
connection (``PROBE_TIMEOUT_S``), so a closed port or an unreachable host is one error line at
once, and ``ray.init`` itself (which retries for minutes against a port that is open but no Ray
server) runs in a thread given the rest of the deadline. A loopback address (``127.0.0.1:PORT``,
``localhost:PORT``) keeps the driver on 127.0.0.1, as the local instance is.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ccnext_core.errors import CCNeXtError

from .fleet import FleetError, FleetSettings, FleetTask, TaskResult, digest_files, run_task, warm_up

RAY_REQUIREMENT = "ray==2.60.0"
CONNECT_DEADLINE_S = 20.0   # the connection attempt (probe + ray.init); with start-up below the 30 s promised
PROBE_TIMEOUT_S = 5.0
# Ray's switch for a cluster of one machine: the node address becomes 127.0.0.1 and every Ray
# server (GCS, raylet, object manager, workers) listens on the loopback interface only.
_LOCAL_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
# What workers inherit from the driver: the project's DDS settings (scripts/ros_env.sh). Processing
# a bag creates no DDS participant, but a worker that ever does stays on this machine's settings.
FORWARDED_ENV = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION",
                 "FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE", "ROS_LOCALHOST_ONLY")


class RayUnavailable(FleetError):
    """--ray was asked for and the ray package cannot be imported."""


class RayStartError(CCNeXtError):
    """Ray could not be started or reached (the run failed, not the command line)."""


def address_host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of ``HOST:PORT`` or ``ray://HOST:PORT``; None for auto / local / other forms."""
    text = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = text.rpartition(":")
    # ASCII digits only: str.isdigit takes '٣' (int: 3) and '²' (int: ValueError); at most 6 kept, so a
    # 5000-digit port is out of range rather than past int()'s digit limit
    if not sep or not (port.isascii() and port.isdigit()) or not host:
        return None
    return host.strip("[]"), int(port.lstrip("0")[:6] or "0")


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine's loopback interface (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """RayStartError unless a TCP connection to the address's host and port opens within
    ``timeout_s`` (nothing is sent); addresses without a port (auto) are left to ray."""
    target = address_host_port(address)
    if target is None:
        return
    try:
        with socket.create_connection(target, timeout=timeout_s):
            pass
    except OSError as err:
        why = "no answer" if isinstance(err, TimeoutError) else (err.strerror or type(err).__name__)
        raise RayStartError(f"cannot reach Ray at {address}: {why} (is `ray start` running there, and "
                            "the port right?)") from err


@contextlib.contextmanager
def _stderr_silenced() -> Iterator[None]:
    """File descriptor 2 to /dev/null for a while: ray's C++ client writes a line per failed
    connection attempt there, below Python's logging; the tool says the outcome in one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def init_within(ray: Any, deadline_s: float, what: str, **options: Any) -> None:
    """``ray.init(**options)`` in a thread; RayStartError when it neither returns nor fails within
    ``deadline_s`` (ray retries a port that is open but no Ray server for minutes). stderr is
    silenced meanwhile (the outcome is one exception)."""
    outcome: dict[str, Any] = {}

    def connect() -> None:
        try:
            ray.init(**options)
            outcome["done"] = True
        except BaseException as err:   # handed to the caller, which raises it again or turns it into a line
            outcome["error"] = err

    thread = threading.Thread(target=connect, name="ray-init", daemon=True)
    with _stderr_silenced():
        thread.start()
        thread.join(max(deadline_s, 0.1))
    if thread.is_alive():
        raise RayStartError(f"cannot {what}: no Ray answer within {CONNECT_DEADLINE_S:g} s")
    if "error" in outcome:
        raise outcome["error"]


def check_address(address: str | None) -> None:
    """Refuse what cannot be a Ray address (typically an input that followed a bare --ray)."""
    if address in (None, "auto", "local"):
        return
    target = address_host_port(address)
    if target is not None and not 0 < target[1] < 65536:   # else "Connection refused" after a probe
        raise FleetError(f"--ray {address}: port {address.rpartition(':')[2]} is not a TCP port (1-65535)")
    rest = address.split("://", 1)[1] if "://" in address else None
    # ray://HOST (the client's default port) or ray://HOST:PORT; 'ray://h:abc' and 'ray://:6379' went to
    # ray.init and failed after the connect deadline
    if target is not None or (rest and not rest.startswith(":") and (":" not in rest or rest.endswith("]"))):
        return
    raise FleetError(f"--ray {address}: not a Ray address (auto, ray://HOST:10001 or HOST:PORT); put the "
                     "inputs before a bare --ray, or write --ray=ADDRESS")


@dataclass(frozen=True)
class WeightsPayload:
    """The weights file or folder as bytes: name, sha256, {relative path: bytes}."""

    name: str
    digest: str
    files: dict[str, bytes]

    @classmethod
    def read(cls, weights: str) -> WeightsPayload | None:
        if not weights:
            return None
        root = Path(weights)
        files = ({root.name: root.read_bytes()} if root.is_file() else
                 {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()})
        return cls(root.name if root.is_file() else "", digest_files(root), files)

    def materialise(self) -> str:
        """A local path holding these weights (written once per machine, atomically)."""
        folder = Path(tempfile.gettempdir()) / f"ccnext-weights-{self.digest[:32]}"
        if not folder.is_dir():
            staging = Path(tempfile.mkdtemp(prefix=folder.name + ".", dir=folder.parent))
            for rel, data in self.files.items():
                target = staging / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(data)
            try:
                os.rename(staging, folder)
            except OSError:   # another worker of this machine was faster
                import shutil

                shutil.rmtree(staging, ignore_errors=True)
        return str(folder / self.name) if self.name else str(folder)


def _ray_run(settings: FleetSettings, weights: WeightsPayload | None, task: FleetTask) -> TaskResult:
    """The Ray task: weights from the object store into a local file, then ``run_task``."""
    if weights is not None:
        settings = replace(settings, values={**settings.values, "weights": weights.materialise()})
    warm_up(settings)   # once per worker process: later calls find the backend built
    return run_task(settings, task)


def import_ray(local: bool) -> Any:
    for name, value in (_LOCAL_ONLY.items() if local else ()):
        os.environ[name] = value   # read by ray at import, inherited by the processes it starts
    try:
        import ray
    except ImportError as err:
        raise RayUnavailable(f"--ray needs the ray package, which is not installed (pip install "
                             f"'{RAY_REQUIREMENT}'; scripts/setup.sh installs it)") from err
    return ray


class RayExecutor:
    """Schedules FleetTasks as Ray tasks of ``threads`` CPUs each, as many in flight as the cluster
    has CPUs for. ``startup_s``: seconds ray.init took (start or connect)."""

    def __init__(self, address: str | None, settings: FleetSettings, num_cpus: int, threads: int) -> None:
        local = address in (None, "local")
        target = None if local else address_host_port(address)
        loopback = local or (target is not None and is_loopback(target[0]))
        ray = import_ray(loopback)
        self._ray = ray
        env = {name: os.environ[name] for name in FORWARDED_ENV if name in os.environ}
        start = time.perf_counter()
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.ERROR,
                                   "log_to_driver": False, "runtime_env": {"env_vars": env} if env else None}
        if loopback:   # the driver's node address: ray would otherwise pick this host's outward one
            options["_node_ip_address"] = "127.0.0.1"
        self._owned = not ray.is_initialized()   # a caller's own ray.init (tests, notebooks) is reused
        what = "start a local Ray instance" if local else f"reach Ray at {address}"
        try:
            if not self._owned:
                pass
            elif local:
                ray.init(num_cpus=num_cpus, **options)
            else:
                probe(address)
                init_within(ray, CONNECT_DEADLINE_S - (time.perf_counter() - start), what,
                            address=address, **options)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
            text = str(err).strip().splitlines()
            raise RayStartError(f"cannot {what}: {text[0] if text else type(err).__name__}") from err
        self.startup_s = time.perf_counter() - start
        self._settings = ray.put(settings)
        self._weights = ray.put(WeightsPayload.read(settings.values.get("weights", "")))
        self._remote = ray.remote(num_cpus=threads, max_retries=0)(_ray_run)
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < threads:
            self.close()
            raise FleetError(f"--threads-per-job {threads}: the Ray cluster has {cpus} CPUs, no task would "
                             "ever start")
        self._capacity = max(1, cpus // max(threads, 1))
        self._refs: dict[Any, FleetTask] = {}

    @property
    def slots(self) -> int:
        return self._capacity - len(self._refs)

    def submit(self, task: FleetTask) -> None:
        self._refs[self._remote.remote(self._settings, self._weights, task)] = task

    def wait(self, timeout: float) -> list[TaskResult]:
        ray = self._ray
        if not self._refs:
            return []
        ready, _ = ray.wait(list(self._refs), num_returns=len(self._refs), timeout=timeout)
        results = []
        for ref in ready:
            task = self._refs.pop(ref)
            try:
                results.append(ray.get(ref))
            except ray.exceptions.TaskCancelledError:
                results.append(TaskResult(task, error="interrupted", interrupted=True))
            except ray.exceptions.RayError as err:
                text = str(err).strip().splitlines()
                first = text[0] if text else type(err).__name__
                results.append(TaskResult(task, error=f"ray task failed: {first}"))
        return results

    def stop(self) -> None:
        for ref in list(self._refs):
            self._ray.cancel(ref)

    def close(self) -> None:
        if self._owned:
            self._ray.shutdown()


__all__ = ["CONNECT_DEADLINE_S", "FORWARDED_ENV", "RAY_REQUIREMENT", "RayExecutor", "RayStartError",
           "RayUnavailable", "WeightsPayload", "address_host_port", "check_address", "import_ray",
           "init_within", "is_loopback", "probe"]
