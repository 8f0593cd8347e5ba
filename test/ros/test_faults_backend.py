"""Fault catalogue, backend side (issue 23): a backend that stops answering, and lifecycle
transitions that tell the truth.

Which issue item each test covers:

1. Liveness of the backend
   - test_the_deadline_follows_the_measured_compute_times: start-up deadline, then max(floor,
     factor x 95th percentile); one slow pair among many does not move it.
   - test_diagnostics_say_stalled_not_busy: a stall is ERROR "stalled", not the "backend is slower
     than the input" WARN that a SIGSTOPped child gave before.
   - test_a_child_past_its_deadline_is_killed_and_replaced: a pair far slower than its history (the
     deadline: floor or 10 x the 95th percentile) -> BackendStalledError, the child killed, the next
     pair in a new one.
   - test_a_slow_first_pair_is_not_a_stall: the first pair gets the start-up deadline.
   - test_a_stopped_child_is_killed_at_once: SIGSTOP -> stalled after about a second, SIGKILLed.
   - test_a_child_stopped_while_loading_fails_construction_with_the_cause
   - test_an_inline_backend_stuck_in_a_pair_is_warned_and_diagnostics_say_stalled: no child to kill:
     one (throttled) warning and /diagnostics "stalled" (not "pairs dropped: busy"); depth back
     when it returns.
   - test_node_child_stopped_while_loading_fails_configure_and_the_node_answers (node process)
   - test_node_stopped_child_is_replaced_and_depth_returns_without_a_transition (node process)
2. Lifecycle transitions that tell the truth
   - test_deactivate_then_activate_during_a_slow_pair_brings_depth_back
   - test_activate_fails_and_opens_nothing_while_an_inline_backend_is_stuck
   - test_lifecycle_activate_fails_with_the_cause_while_the_backend_is_stuck
   - test_a_child_restarted_from_a_thread_outlives_the_thread (PR_SET_PDEATHSIG is per thread)
   - test_node_child_restarted_by_the_worker_survives_deactivate (node process)
   - test_node_sigint_with_a_stopped_child_ends_within_5_s (node process)
3. (Clear) error advice that is true
   - test_a_child_killed_while_loading_promises_no_next_pair
   - test_a_child_stopped_while_loading_fails_construction_with_the_cause,
     test_node_child_stopped_while_loading_fails_configure_and_the_node_answers (the wording)

The node-process tests share one depth_lifecycle_node (ccnext on small untrained weights, its
backend in a child process) and run in order, like test_faults.py's lifecycle cases.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
import test_depth_node as base  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from fault_harness import SECOND, NodeProcess, StereoRig  # noqa: E402
from fault_harness import child_pids as _children  # noqa: E402
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from ccnext_core.runtime.backend import BackendConfig  # noqa: E402
from ccnext_core.runtime.isolated import (  # noqa: E402
    BackendProcessError,
    BackendStalledError,
    ChildProcessBackend,
    ComputeDeadline,
)
from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher  # noqa: E402
from ccnext_ros import depth_node  # noqa: E402
from ccnext_ros.conversions import stamp_to_ns  # noqa: E402
from ccnext_ros.depth_lifecycle_node import DepthLifecycleNode  # noqa: E402
from ccnext_ros.diagnostics import StatusFigures, level_and_message  # noqa: E402

pytestmark = [pytest.mark.ros]
harness_factory = base.harness_factory
SGBM = BackendConfig(name="sgbm", sgbm=SgbmConfig(disparity_range=32, correlation_window_size=5))


# ChildProcessBackend -------------------------------------------------------------------------
# A child whose backend sleeps as long as the pair says: left[0, 0, 0] / 10 seconds per pair, and
# LOAD_S seconds while it is built (loading weights).
_SLOW_CHILD = """
import sys, time
import ccnext_core.runtime.backend as backend
from ccnext_core.runtime import isolated
built = backend.make_backend
class Slow:
    def __init__(self, inner):
        self.inner, self.name, self.delta_d = inner, inner.name, getattr(inner, "delta_d", 1 / 16)
    def compute(self, left, right):
        time.sleep(float(left[0, 0, 0]) / 10)
        return self.inner.compute(left, right)
    def disparity_search_range(self, width):
        return self.inner.disparity_search_range(width)
def make(config):
    time.sleep(float(sys.argv[1]))
    return Slow(built(config))
backend.make_backend = make
sys.exit(isolated.main(sys.argv[2:]))
"""


class _SlowChild(ChildProcessBackend):
    """ChildProcessBackend running _SLOW_CHILD (marked in its command line for _children)."""

    load_s = 0.0

    def _command(self, socket_fd, alive_fd):
        command = super()._command(socket_fd, alive_fd)
        return [sys.executable, "-c", _SLOW_CHILD, str(self.load_s), *command[3:], "slow-child-marker"]


def _pair(tenths=0, height=64, width=160):
    left = np.random.default_rng(1).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    right = np.roll(left, -6, axis=1)
    left[0, 0, 0] = tenths
    return left, right


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for(condition, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    return condition()


def test_the_deadline_follows_the_measured_compute_times():
    deadline = ComputeDeadline(floor_s=2.0, factor=10.0, startup_s=60.0, kept=50)
    assert deadline.seconds() == 60.0 and "start-up" in deadline.describe()
    deadline.record(0.01)
    assert deadline.seconds() == 2.0                      # the floor
    for _ in range(40):
        deadline.record(0.5)
    deadline.record(30.0)                                 # one slow pair: not the 95th percentile
    assert deadline.seconds() == pytest.approx(5.0)
    assert "95th percentile of the last 42 pairs" in deadline.describe()
    deadline.record(float("nan"))                         # nothing measured: ignored
    deadline.reset()
    assert deadline.seconds() == 60.0 and not deadline.started


def test_diagnostics_say_stalled_not_busy():
    figures = StatusFigures(period_s=1.0, left_images_per_s=10.0, right_images_per_s=10.0, pairs_per_s=10.0,
                            outputs_per_s=0.0, pairs=10, outputs=0, dropped_newer=9, dropped_newer_total=9,
                            dropped_unpaired_total=0, median_latency_s=None, backend="ccnext", idle=False,
                            input_publishers=2, input_warnings=0, backend_failures=0, stalled_s=12.4)
    level, message = level_and_message(figures)
    assert level == DiagnosticStatus.ERROR
    assert message.startswith("backend ccnext stalled: no answer for 12 s")


@pytest.mark.timeout(90)
def test_a_child_past_its_deadline_is_killed_and_replaced():
    child = _SlowChild(SGBM, ComputeDeadline(floor_s=3.0, factor=10.0, startup_s=60.0))
    try:
        fast = _pair(0)
        expected = child.compute(*fast)
        for _ in range(3):
            child.compute(*fast)
        first = child.pid
        start = time.monotonic()
        with pytest.raises(BackendStalledError, match=r"did not answer for .*\(deadline 3\.0 s") as caught:
            child.compute(*_pair(250))   # 25 s in the child; its history says milliseconds
        assert time.monotonic() - start < 20.0   # the pair would have taken 25 s
        assert "killed, a new one starts with the next pair" in str(caught.value)
        assert not _alive(first)
        np.testing.assert_array_equal(child.compute(*fast), expected)
        assert child.starts == 2 and child.pid != first
    finally:
        child.close()


@pytest.mark.timeout(90)
def test_a_slow_first_pair_is_not_a_stall():
    child = _SlowChild(SGBM, ComputeDeadline(floor_s=0.5, factor=2.0, startup_s=60.0))
    try:
        assert child.compute(*_pair(20)).shape == (64, 160)   # 2 s: lazy initialisation, say
        assert child.starts == 1 and child.deadline.started
        assert child.deadline.seconds() >= 0.5
    finally:
        child.close()


@pytest.mark.timeout(90)
def test_a_stopped_child_is_killed_at_once():
    child = ChildProcessBackend(SGBM)   # the default deadline: 5 s floor
    try:
        left, right = _pair()
        expected = child.compute(left, right)
        first = child.pid
        os.kill(first, signal.SIGSTOP)
        start = time.monotonic()
        with pytest.raises(BackendStalledError, match="is stopped"):
            child.compute(left, right)
        took = time.monotonic() - start
        print(f"SIGSTOPped child: BackendStalledError after {took:.2f} s")
        assert took < 10.0   # generous (load): "is stopped" above says the stop was seen, not the 5 s floor
        assert _wait_for(lambda: not _alive(first), 5.0), "the stopped child was not killed"
        np.testing.assert_array_equal(child.compute(left, right), expected)
        assert child.starts == 2
    finally:
        child.close()


def _construct_in_thread(make):
    """Run make() on a thread; (thread, outcome dict with 'backend' or 'error')."""
    outcome = {}

    def run():
        try:
            outcome["backend"] = make()
        except BaseException as err:  # the test looks at it
            outcome["error"] = err
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, outcome


@pytest.mark.timeout(60)
def test_a_child_stopped_while_loading_fails_construction_with_the_cause():
    _SlowChild.load_s = 5.0
    try:
        thread, outcome = _construct_in_thread(lambda: _SlowChild(SGBM))
        (pid,) = _wait_for(lambda: _children(os.getpid(), b"slow-child-marker"), 20.0)
        os.kill(pid, signal.SIGSTOP)
        thread.join(20.0)
        assert not thread.is_alive(), "construction never returned for a stopped child"
    finally:
        _SlowChild.load_s = 0.0
        for left in _children(os.getpid(), b"slow-child-marker"):
            os.kill(left, signal.SIGKILL)
    error = outcome.get("error")
    assert isinstance(error, BackendStalledError), outcome
    assert "is stopped" in str(error) and "while loading" in str(error)
    assert "next pair" not in str(error)   # there is no backend, so no next pair
    assert _wait_for(lambda: not _alive(pid), 5.0)


@pytest.mark.timeout(60)
def test_a_child_killed_while_loading_promises_no_next_pair():
    _SlowChild.load_s = 5.0
    try:
        thread, outcome = _construct_in_thread(lambda: _SlowChild(SGBM))
        (pid,) = _wait_for(lambda: _children(os.getpid(), b"slow-child-marker"), 20.0)
        os.kill(pid, signal.SIGKILL)
        thread.join(20.0)
    finally:
        _SlowChild.load_s = 0.0
    error = outcome.get("error")
    assert isinstance(error, BackendProcessError), outcome
    assert "signal 9" in str(error) and "while loading" in str(error)
    assert "next pair" not in str(error)


@pytest.mark.timeout(60)
def test_a_child_restarted_from_a_thread_outlives_the_thread():
    """PR_SET_PDEATHSIG fires when the parent *thread* that started the child ends: a child restarted
    on a worker thread must live on after that thread is gone."""
    child = ChildProcessBackend(SGBM)
    try:
        left, right = _pair()
        expected = child.compute(left, right)
        os.kill(child.pid, signal.SIGKILL)
        with pytest.raises(BackendProcessError, match="signal 9"):
            child.compute(left, right)
        worker = threading.Thread(target=child.compute, args=(left, right))   # restarts the child
        worker.start()
        worker.join(30.0)
        second = child.pid
        assert child.starts == 2 and second is not None
        time.sleep(1.0)   # the thread has ended: a PDEATHSIG would have been sent by now
        assert _alive(second), "the child died with the thread that started it"
        np.testing.assert_array_equal(child.compute(left, right), expected)
        assert child.pid == second and child.starts == 2
    finally:
        child.close()


# the node in this process: an in-process backend that blocks ------------------------------------
class GatedSgbm(SgbmMatcher):
    """sgbm that, while `blocking` is set, waits inside compute until `gate` opens."""

    def __init__(self):
        super().__init__(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
        self.gate, self.entered = threading.Event(), threading.Event()
        self.blocking = False

    def compute(self, left, right):
        if self.blocking:
            self.entered.set()
            self.gate.wait(120.0)
        return super().compute(left, right)


class _Logger:
    def __init__(self):
        self.infos, self.warnings, self.errors = [], [], []

    def info(self, message):
        self.infos.append(message)

    def warning(self, message):
        self.warnings.append(message)

    def error(self, message):
        self.errors.append(message)


def _block_one_pair(harness, backend, stamp):
    """Publish a pair that the backend blocks on; returns once the worker is inside it."""
    backend.blocking = True
    harness.publish_infos(stamp)
    harness.publish_pair(stamp)
    assert harness.spin_until(backend.entered.is_set, 20.0), "the blocking pair never reached the backend"


@pytest.mark.timeout(120)
def test_an_inline_backend_stuck_in_a_pair_is_warned_and_diagnostics_say_stalled(harness_factory):
    backend = GatedSgbm()
    harness = harness_factory(backend=backend, status_period_s=0.5, warning_throttle_s=60.0)
    node = harness.node
    diagnostics = []
    harness.io.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    try:
        assert harness.depth_for(10 * SECOND, timeout=30.0) is not None
        node._deadline = ComputeDeadline(floor_s=1.0, factor=10.0, startup_s=30.0)
        node._deadline.record(0.05)
        logger = _Logger()
        node.get_logger = lambda: logger
        _block_one_pair(harness, backend, 20 * SECOND)
        for i in range(40):   # the cameras go on at 10 Hz: pairs pile up behind the stuck one
            harness.publish_infos(20 * SECOND + (i + 1) * SECOND // 10)
            harness.publish_pair(20 * SECOND + (i + 1) * SECOND // 10)
            harness.spin_until(lambda: False, 0.1)
        stalled = [w for w in logger.warnings if "stalled" in w]
        assert len(stalled) == 1, logger.warnings   # throttled: one line, not one per second
        assert f"{backend.name}: stalled: no answer for" in stalled[0] and "deadline 1.0 s" in stalled[0]
        messages = [s.message for array in diagnostics for s in array.status]
        assert any(m.startswith(f"backend {backend.name} stalled: no answer for") for m in messages), messages
        assert not any("dropped" in m for m in messages[-3:]), messages
    finally:
        backend.blocking = False
        backend.gate.set()
    assert harness.depth_for(40 * SECOND, timeout=30.0) is not None, "depth did not come back"


@pytest.mark.timeout(120)
def test_deactivate_then_activate_during_a_slow_pair_brings_depth_back(harness_factory, monkeypatch):
    """A pair slower than deactivate's wait, then deactivate + activate: the old worker leaves with its
    own closed mailbox and a new one starts (before: no new worker, depth never came back)."""
    monkeypatch.setattr(depth_node, "_WORKER_JOIN_S", 3.0)
    backend = GatedSgbm()
    harness = harness_factory(backend=backend)
    node = harness.node
    assert harness.depth_for(10 * SECOND, timeout=30.0) is not None
    _block_one_pair(harness, backend, 20 * SECOND)
    node.deactivate_pipeline()
    assert node._worker.is_alive(), "the pair should outlast deactivate's wait"
    opener = threading.Timer(0.3, backend.gate.set)   # the slow pair ends while activate waits
    opener.start()
    backend.blocking = False
    node.activate_pipeline()
    opener.join()
    harness.wait_connected()
    assert harness.depth_for(30 * SECOND, timeout=30.0) is not None, "depth never returned after activate"
    assert not any(stamp_to_ns(m.header.stamp) == 20 * SECOND for m in harness.received["depth"])


@pytest.mark.timeout(120)
def test_activate_fails_and_opens_nothing_while_an_inline_backend_is_stuck(harness_factory, monkeypatch):
    monkeypatch.setattr(depth_node, "_WORKER_JOIN_S", 0.5)
    backend = GatedSgbm()
    harness = harness_factory(backend=backend)
    node = harness.node
    assert harness.depth_for(10 * SECOND, timeout=30.0) is not None
    _block_one_pair(harness, backend, 20 * SECOND)
    node.deactivate_pipeline()
    try:
        with pytest.raises(BackendStalledError, match="still inside a pair from before the deactivate"):
            node.activate_pipeline()
        assert node._pub_depth is None and node._inputs == {}   # it says inactive, and it is
    finally:
        backend.blocking = False
        backend.gate.set()
    node.activate_pipeline()   # the pair returned: activate works
    harness.wait_connected()
    assert harness.depth_for(30 * SECOND, timeout=30.0) is not None


@pytest.mark.timeout(60)
def test_lifecycle_activate_fails_with_the_cause_while_the_backend_is_stuck(ros_context, monkeypatch):
    monkeypatch.setattr(depth_node, "_WORKER_JOIN_S", 0.2)
    node = DepthLifecycleNode(context=ros_context, backend=GatedSgbm(),
                              parameter_overrides=[Parameter("status_period_s", value=0.0)])
    stuck = threading.Event()
    worker = threading.Thread(target=stuck.wait, args=(60.0,), daemon=True)
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        worker.start()
        node._old_workers = [worker]   # what a deactivate leaves behind a stuck in-process pair
        logger = _Logger()
        node.get_logger = lambda: logger
        assert node.trigger_activate() == TransitionCallbackReturn.FAILURE
        assert node._state_machine.current_state[1] == "inactive"
        cause = "activate failed: backend sgbm is still inside a pair"
        assert any(e.startswith(cause) for e in logger.errors), logger.errors
        stuck.set()
        worker.join(5.0)
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    finally:
        stuck.set()
        node.destroy_node()


# the node as a process: ccnext in a child ---------------------------------------------------------
LC_NS = "/faults_backend"


class _Lifecycle:
    """change_state / get_state of the node, through the rig's node; requests may be left pending."""

    def __init__(self, rig, process):
        self.rig, self.process = rig, process
        self.change = rig.node.create_client(ChangeState, f"{process.fqn}/change_state")
        self.get = rig.node.create_client(GetState, f"{process.fqn}/get_state")
        assert self.change.wait_for_service(timeout_sec=60.0), process.output()[-3000:]

    def request(self, transition_id):
        request = ChangeState.Request()
        request.transition.id = transition_id
        return self.change.call_async(request)

    def result(self, future, timeout=60.0):
        assert self.rig.spin_until(future.done, timeout), ("no answer", self.process.output()[-3000:])
        return future.result()

    def by_id(self, transition_id, timeout=120.0):
        return self.result(self.request(transition_id), timeout).success

    def state(self):
        return self.result(self.get.call_async(GetState.Request()), 20.0).current_state.id


@pytest.fixture(scope="module")
def lifecycle_ccnext(random_checkpoint):
    context = rclpy.context.Context()
    rclpy.init(context=context)
    params = {"weights": str(random_checkpoint), "device": "cpu", "input_width": 128, "input_height": 64,
              "image_qos_reliability": "reliable", "warning_throttle_s": 60.0, "status_period_s": 0.0}
    process = NodeProcess("depth_lifecycle_backend", LC_NS, params, program="depth_lifecycle_node")
    rig = StereoRig(context, LC_NS, name="fault_rig_backend")
    try:
        yield process, rig, _Lifecycle(rig, process)
    finally:
        rig.close()
        process.stop()
        rclpy.try_shutdown(context=context)


def _active(process, rig, client):
    """Drive the node to active with depth flowing (each node-process test can run alone)."""
    steps = {State.PRIMARY_STATE_UNCONFIGURED: Transition.TRANSITION_CONFIGURE,
             State.PRIMARY_STATE_INACTIVE: Transition.TRANSITION_ACTIVATE}
    while (now := client.state()) != State.PRIMARY_STATE_ACTIVE:
        assert now in steps and client.by_id(steps[now]), process.output()[-3000:]
    assert rig.wait_connected(process), process.output()[-3000:]
    assert _depth_after(rig, rig.stamp, 60.0), process.output()[-3000:]


def _depth_after(rig, stamp, timeout):
    """Stream good pairs until a depth stamped >= `stamp` arrives; True if one did."""
    rig.stamp = max(rig.stamp, stamp)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rig.publish(rig.next_stamp())
        rig.spin(0.1)
        if any(stamp_to_ns(m.header.stamp) >= stamp for _, m in rig.depth):
            return True
    return False


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_node_child_stopped_while_loading_fails_configure_and_the_node_answers(lifecycle_ccnext):
    process, rig, client = lifecycle_ccnext
    assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
    mark = process.mark()
    future = client.request(Transition.TRANSITION_CONFIGURE)
    found = []
    assert rig.spin_until(lambda: found.extend(_children(process.process.pid)) or found, 60.0)
    os.kill(found[0], signal.SIGSTOP)
    assert not client.result(future, 60.0).success, "configure must fail, not hang"
    assert client.state() == State.PRIMARY_STATE_UNCONFIGURED   # and the node answers
    failed = [line for line in process.since(mark) if "configure failed:" in line]
    assert len(failed) == 1 and "is stopped" in failed[0] and "while loading" in failed[0], failed
    assert "next pair" not in failed[0]
    assert _wait_for(lambda: not _alive(found[0]), 5.0)
    assert client.by_id(Transition.TRANSITION_CONFIGURE)   # the same request works now
    assert process.alive() and not process.tracebacks(mark)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_node_stopped_child_is_replaced_and_depth_returns_without_a_transition(lifecycle_ccnext):
    process, rig, client = lifecycle_ccnext
    _active(process, rig, client)
    (first,) = _children(process.process.pid)
    mark = process.mark()
    os.kill(first, signal.SIGSTOP)
    stopped_at = time.monotonic()
    resumed = rig.stamp + 10 * SECOND
    assert _depth_after(rig, resumed, 120.0), ("depth never came back", process.output()[-3000:])
    print(f"stopped child: depth of a pair published >= 1 s after the SIGSTOP back after "
          f"{time.monotonic() - stopped_at:.1f} s (a restart: torch imported again)")
    warned = [line for line in process.since(mark) if "WARN" in line and "backend failed" in line]
    assert len(warned) == 1 and "BackendStalledError" in warned[0], warned
    assert f"process {first} is stopped" in warned[0], warned
    assert not _alive(first)
    (second,) = _children(process.process.pid)
    assert second != first
    assert client.state() == State.PRIMARY_STATE_ACTIVE and not process.tracebacks(mark)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_node_child_restarted_by_the_worker_survives_deactivate(lifecycle_ccnext):
    """A child the worker thread restarted (after a crash); deactivate ends that thread, and the child
    must live on: activate gives depth without a restart."""
    process, rig, client = lifecycle_ccnext
    _active(process, rig, client)
    (crashed,) = _children(process.process.pid)
    os.kill(crashed, signal.SIGKILL)   # the next pair restarts it, on the worker thread
    assert _depth_after(rig, rig.stamp + 5 * SECOND, 120.0), process.output()[-3000:]
    (child,) = _children(process.process.pid)
    assert child != crashed
    mark = process.mark()
    assert client.by_id(Transition.TRANSITION_DEACTIVATE)
    time.sleep(1.5)
    assert _alive(child), "the backend process died with the worker thread that started it"
    assert client.by_id(Transition.TRANSITION_ACTIVATE)
    assert rig.wait_connected(process), process.output()[-3000:]
    assert _depth_after(rig, rig.stamp, 60.0), process.output()[-3000:]
    assert _children(process.process.pid) == [child]
    assert not [line for line in process.since(mark) if "backend failed" in line], process.since(mark)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_node_sigint_with_a_stopped_child_ends_within_5_s(lifecycle_ccnext):
    process, rig, client = lifecycle_ccnext
    _active(process, rig, client)
    (child,) = _children(process.process.pid)
    os.kill(child, signal.SIGSTOP)
    rig.stream(0.5)   # a pair is in the stopped child now
    start = time.monotonic()
    process.process.send_signal(signal.SIGINT)
    try:
        code = process.process.wait(10.0)
    except Exception:  # TimeoutExpired: the assertion below says it
        code = None
    took = time.monotonic() - start
    print(f"SIGINT with a stopped backend process: exit {code} after {took:.2f} s")
    try:
        assert code == 0 and took < 5.0, (code, took, process.output()[-3000:])
        assert _wait_for(lambda: not _alive(child), 5.0), "the stopped backend process outlived the node"
        assert not process.tracebacks(), process.output()[-3000:]
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)
