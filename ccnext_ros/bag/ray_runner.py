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
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ccnext_core.errors import CCNeXtError

from .fleet import FleetError, FleetSettings, FleetTask, TaskResult, digest_files, run_task, warm_up

RAY_REQUIREMENT = "ray==2.60.0"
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


def check_address(address: str | None) -> None:
    """Refuse what cannot be a Ray address (typically an input that followed a bare --ray)."""
    if address in (None, "auto", "local"):
        return
    if "://" in address or (":" in address and address.rsplit(":", 1)[1].isdigit()):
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
        import time

        local = address in (None, "local")
        ray = import_ray(local)
        self._ray = ray
        env = {name: os.environ[name] for name in FORWARDED_ENV if name in os.environ}
        start = time.perf_counter()
        options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.ERROR,
                                   "log_to_driver": False, "runtime_env": {"env_vars": env} if env else None}
        self._owned = not ray.is_initialized()   # a caller's own ray.init (tests, notebooks) is reused
        try:
            if not self._owned:
                pass
            elif local:
                ray.init(num_cpus=num_cpus, **options)
            else:
                ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as err:
            text = str(err).strip().splitlines()
            what = "start a local Ray instance" if local else f"reach Ray at {address}"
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


__all__ = ["FORWARDED_ENV", "RAY_REQUIREMENT", "RayExecutor", "RayStartError", "RayUnavailable",
           "WeightsPayload", "check_address", "import_ray"]
