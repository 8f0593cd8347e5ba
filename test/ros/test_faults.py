"""The fault catalogue: what cameras, parameter files and lifecycle managers do to a REAL node process.

One depth_node process (sgbm, reliable inputs, warnings throttled to 1 s) takes every input fault
in turn (FAULTS); after each the test asserts that the process is alive, that no traceback is in
its output, that the fault got a warning naming it and throttled (not one per image), that depth
comes within 1 s of good input again, and that every /disparity in the case was computed with the
range the parameters say. Live parameter changes check that /disparity and the depth validity
follow the new values within two pairs. A depth_lifecycle_node process (use_sim_time without
/clock) takes every transition id in every state, configure-time parameters while unconfigured,
and one camera only. The processes are shared by the cases, so the file stays fast.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from fault_harness import FRAME_NS, SECOND, NodeProcess, StereoRig  # noqa: E402
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

NS = "/faults"
THROTTLE_S = 1.0
RANGE = scene.SGBM_RANGE
PARAMS = {"disparity_range": RANGE, "correlation_window_size": 5, "image_qos_reliability": "reliable",
          "warning_throttle_s": THROTTLE_S, "status_period_s": 0.0}
_DIAGNOSIS_S = 4.2   # two diagnosis periods (2 s): the first may still see the last good images


@pytest.fixture(scope="module")
def context():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


@pytest.fixture(scope="module")
def plain(context):
    process = NodeProcess("depth_node_faults", NS, PARAMS)
    rig = StereoRig(context, NS)
    try:
        assert rig.wait_connected(process), process.output()[-3000:]
        assert rig.recovery_s(timeout=30.0) is not None, process.output()[-3000:]
        yield process, rig
    finally:
        rig.close()
        process.stop()


# the faults ----------------------------------------------------------------------------------
def _one_side(side: str) -> Callable[[StereoRig], None]:
    def bad(rig: StereoRig) -> None:
        rig.stream(_DIAGNOSIS_S, lambda r, s: r.publish(s, sides=(side,)))
    return bad


def _incompatible_qos(rig: StereoRig) -> None:
    """The left camera publishes best effort; the node's subscription is reliable (no images)."""
    best_effort = rig.node.create_publisher(Image, f"{NS}/left/image_rect",
                                            QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        def frame(r: StereoRig, stamp: int) -> None:
            left, _ = scene.pair_msgs(stamp)
            r.publish(stamp, sides=("right",))
            best_effort.publish(left)
        rig.stream(_DIAGNOSIS_S, frame)
    finally:
        rig.node.destroy_publisher(best_effort)


def _restart(rig: StereoRig) -> None:
    rig.stamp -= 60 * SECOND   # the driver restarted: its clock starts over, earlier
    rig.stream(1.0)


def _reordered(rig: StereoRig) -> None:
    def two_swapped(r: StereoRig, stamp: int) -> None:
        later = r.next_stamp()
        r.publish(later)
        r.publish(stamp)
    rig.stream(1.0, two_swapped)


def _duplicated(rig: StereoRig) -> None:
    def twice(r: StereoRig, stamp: int) -> None:
        r.publish(stamp)
        r.publish(stamp)
    rig.stream(1.0, twice)


def _bad_infos(change: Callable) -> Callable[[StereoRig], None]:
    def bad(rig: StereoRig) -> None:
        def frame(r: StereoRig, stamp: int) -> None:
            infos = scene.camera_info_msgs(stamp)
            change(*infos)
            r.publish(stamp, infos=infos)
        rig.stream(1.0, frame)
    return bad


def _zeros(left, right) -> None:
    for msg in (left, right):
        msg.k, msg.p = [0.0] * 9, [0.0] * 12


def _nan(left, right) -> None:
    left.p = [math.nan] * 12


def _zero_baseline(left, right) -> None:
    right.p = list(left.p)


def _images(make: Callable[[int], tuple[Image, Image]]) -> Callable[[StereoRig], None]:
    def bad(rig: StereoRig) -> None:
        rig.stream(1.0, lambda r, s: r.publish(s, *make(s)))
    return bad


def _encoding_change(stamp: int) -> tuple[Image, Image]:
    left, right = scene.pair_msgs(stamp)
    left.encoding = "nv12"
    return left, right


def _size_change(stamp: int) -> tuple[Image, Image]:
    small = scene.texture(height=32, width=80)
    return scene.image_msg(small, stamp), scene.image_msg(np.roll(small, -6, axis=1), stamp)


def _late_infos(rig: StereoRig) -> None:
    """Every camera_info comes 2 s after its image (a driver that publishes them from a slow thread)."""
    def frame(r: StereoRig, stamp: int) -> None:
        r.publish(stamp, with_infos=False)
        late = stamp - 20 * FRAME_NS
        left, right = scene.camera_info_msgs(late)
        r.pubs["left/camera_info"].publish(left)
        r.pubs["right/camera_info"].publish(right)
    rig.stream(2.6, frame)


@dataclass(frozen=True)
class Fault:
    name: str
    bad: Callable[[StereoRig], None]
    warning: str        # in the warning line that names the problem
    seconds: float      # how long the bad input lasts (bounds the throttled warnings)


FAULTS = (
    Fault("left_only", _one_side("left"), f"{NS}/right/image_rect: no images from the right camera",
          _DIAGNOSIS_S),
    Fault("right_only", _one_side("right"), f"{NS}/left/image_rect: no images from the left camera",
          _DIAGNOSIS_S),
    Fault("incompatible_qos", _incompatible_qos, f"{NS}/left/image_rect: no images from the left camera",
          _DIAGNOSIS_S),
    Fault("camera_restart", _restart, f"{NS}/left/image_rect: non-monotonic stamps: stamp went back", 1.0),
    Fault("stamps_reordered", _reordered, f"{NS}/left/image_rect: non-monotonic stamps: stamp went back",
          1.0),
    Fault("stamps_duplicated", _duplicated, f"{NS}/left/image_rect: non-monotonic stamps: repeated stamp",
          1.0),
    Fault("camera_info_zeros", _bad_infos(_zeros), "unusable calibration: left camera_info: fx must be > 0",
          1.0),
    Fault("camera_info_nan", _bad_infos(_nan), "unusable calibration: left camera_info: P has non-finite",
          1.0),
    Fault("camera_info_zero_baseline", _bad_infos(_zero_baseline), "so the baseline is 0", 1.0),
    Fault("encoding_change", _images(_encoding_change), f"{NS}/left/image_rect: unsupported image encoding "
          "'nv12'", 1.0),
    Fault("size_change", _images(_size_change), "camera_info is 160x64 but the images are 80x32", 1.0),
    Fault("camera_info_late", _late_infos, f"{NS}/left/camera_info: camera_info arrives late", 2.6),
)


def _tail(process: NodeProcess, mark: int) -> str:
    return "\n".join(process.since(mark)[-30:])


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fault", FAULTS, ids=[f.name for f in FAULTS])
def test_input_fault(plain, fault):
    process, rig = plain
    rig.spin(THROTTLE_S + 0.1)   # the previous case's warnings are out of the throttle window
    mark, start = process.mark(), time.monotonic()
    fault.bad(rig)
    rig.spin(0.3)
    assert process.alive(), _tail(process, mark)
    assert not process.tracebacks(mark), _tail(process, mark)
    named = process.warnings_since(mark, fault.warning)
    assert 1 <= len(named) <= 1 + fault.seconds / THROTTLE_S, _tail(process, mark)
    recovery = rig.recovery_s()
    assert recovery is not None and recovery <= 1.0, (recovery, _tail(process, mark))
    _, disparities = rig.arrived_after(start)
    assert disparities and {m.max_disparity for m in disparities} == {RANGE - 1}
    assert process.alive() and not process.tracebacks(mark)


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("side", "outputs"), [("left", True), ("right", False)],
                         ids=["left_only", "right_idle"])
def test_one_camera_from_the_start(context, side, outputs):
    """A driver that starts before the other one (or a dead camera): no image ever from one side."""
    ns = f"/faults_one_{side}"
    process = NodeProcess(f"depth_node_one_{side}", ns, PARAMS)
    rig = StereoRig(context, ns, name=f"fault_rig_{side}", outputs=outputs)
    silent = "right" if side == "left" else "left"
    try:
        assert rig.spin_until(lambda: all(p.get_subscription_count() > 0 for p in rig.pubs.values())
                              or not process.alive(), 60.0), process.output()[-3000:]
        _one_side(side)(rig)
        assert process.alive(), process.output()[-3000:]
        assert not process.tracebacks(), process.output()[-3000:]
        named = process.warnings_since(0, f"{ns}/{silent}/image_rect: no images from the {silent} camera")
        assert 1 <= len(named) <= 1 + _DIAGNOSIS_S / THROTTLE_S, process.output()[-3000:]
        if outputs:
            recovery = rig.recovery_s()
            assert recovery is not None and recovery <= 1.0, process.output()[-3000:]
    finally:
        rig.close()
        process.stop()


# live parameters -----------------------------------------------------------------------------
def _settings_follow(rig: StereoRig, process: NodeProcess, values: dict, max_disparity: int,
                     all_invalid: bool) -> None:
    """After one SetParameters request with `values`, every output from the second pair on has them."""
    mark = process.mark()
    results = rig.set_parameters(process.fqn, values)
    assert all(r.successful for r in results), [r.reason for r in results]
    since = time.monotonic()
    stamps = rig.stream(1.0)
    rig.spin(0.5)
    after_two = set(stamps[1:])
    depth, disparity = ([m for m in msgs if stamp_to_ns(m.header.stamp) in after_two]
                        for msgs in rig.arrived_after(since))
    assert len(disparity) >= 3 and len(depth) >= 3, _tail(process, mark)
    assert {m.max_disparity for m in disparity} == {max_disparity}, _tail(process, mark)
    for msg in depth:
        assert np.isnan(image_to_array(msg)).all() == all_invalid, stamp_to_ns(msg.header.stamp)
    assert process.alive() and not process.tracebacks(mark)


@pytest.mark.timeout(60)
def test_live_sgbm_and_depth_changes_in_one_request_are_all_applied(plain):
    process, rig = plain
    # rclpy sets a request's parameters one at a time: the second must not hide the first's matcher.
    _settings_follow(rig, process, {"disparity_range": 2 * RANGE, "min_depth": 1.5}, 2 * RANGE - 1, True)
    # The same range again (ros2 param load of an edited dump) and a depth change alone.
    _settings_follow(rig, process, {"disparity_range": 2 * RANGE}, 2 * RANGE - 1, True)
    _settings_follow(rig, process, {"min_depth": 0.1}, 2 * RANGE - 1, False)
    # A whole dump at once, the range changed in the middle.
    dump = {"min_disparity": 0, "disparity_range": RANGE, "correlation_window_size": 5, "min_depth": 0.1,
            "max_depth": 100.0}
    _settings_follow(rig, process, dump, RANGE - 1, False)


@pytest.mark.timeout(60)
def test_a_status_period_that_floods_the_log_is_refused_live(plain):
    process, rig = plain
    mark = process.mark()
    [result] = rig.set_parameters(process.fqn, {"status_period_s": 0.001})
    assert not result.successful and "status_period_s" in result.reason
    assert process.alive() and rig.recovery_s() is not None
    assert not [line for line in process.since(mark) if "status:" in line]


@pytest.mark.timeout(60)
def test_node_stops_cleanly_after_the_faults(plain):
    process, rig = plain
    rig.stream(0.5)                 # stopped while pairs flow
    mark = process.mark()
    assert process.stop() == 0, _tail(process, mark)
    assert not process.tracebacks(), process.output()[-3000:]
    assert not [line for line in process.since(mark) if "Failed to publish log message" in line], \
        _tail(process, mark)


# lifecycle -----------------------------------------------------------------------------------
LIFECYCLE_NS = "/faults_lc"
_TRANSITION_IDS = sorted({getattr(Transition, n) for n in dir(Transition) if n.startswith("TRANSITION_")}
                         | {99, 255})


class _Lifecycle:
    def __init__(self, rig: StereoRig, process: NodeProcess) -> None:
        self.rig, self.process = rig, process
        self.change = rig.node.create_client(ChangeState, f"{process.fqn}/change_state")
        self.get = rig.node.create_client(GetState, f"{process.fqn}/get_state")
        assert self.change.wait_for_service(timeout_sec=60.0), process.output()[-3000:]

    def _call(self, client, request):
        future = client.call_async(request)
        assert self.rig.spin_until(future.done, 20.0), self.process.output()[-3000:]
        return future.result()

    def state(self) -> int:
        return self._call(self.get, GetState.Request()).current_state.id

    def by_id(self, transition_id: int) -> bool:
        request = ChangeState.Request()
        request.transition.id = transition_id   # no label: Nav2's lifecycle manager sends ids
        return self._call(self.change, request).success


_AVAILABLE = {   # state -> transition ids it has (lifecycle_msgs' state machine)
    State.PRIMARY_STATE_UNCONFIGURED: {Transition.TRANSITION_CONFIGURE,
                                       Transition.TRANSITION_UNCONFIGURED_SHUTDOWN},
    State.PRIMARY_STATE_INACTIVE: {Transition.TRANSITION_CLEANUP, Transition.TRANSITION_ACTIVATE,
                                   Transition.TRANSITION_INACTIVE_SHUTDOWN},
    State.PRIMARY_STATE_ACTIVE: {Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_ACTIVE_SHUTDOWN},
}


@pytest.fixture(scope="module")
def lifecycle(context):
    params = {**PARAMS, "use_sim_time": True, "status_period_s": 0.5}   # and no /clock
    process = NodeProcess("depth_lifecycle_faults", LIFECYCLE_NS, params, program="depth_lifecycle_node")
    rig = StereoRig(context, LIFECYCLE_NS, name="fault_rig_lifecycle")
    try:
        yield process, rig, _Lifecycle(rig, process)
    finally:
        rig.close()
        process.stop()


def _drive(client: _Lifecycle, state: int) -> None:
    """Up the lifecycle by id from unconfigured/inactive to `state`."""
    steps = {State.PRIMARY_STATE_UNCONFIGURED: Transition.TRANSITION_CONFIGURE,
             State.PRIMARY_STATE_INACTIVE: Transition.TRANSITION_ACTIVATE}
    while (now := client.state()) != state:
        assert now in steps and client.by_id(steps[now]), client.process.output()[-3000:]


@pytest.mark.timeout(90)
def test_lifecycle_configure_time_parameters_are_set_while_unconfigured(lifecycle, tmp_path):
    process, rig, client = lifecycle
    assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
    results = rig.set_parameters(process.fqn, {"backend": "ccnext", "weights": str(tmp_path / "none.pt")})
    assert all(r.successful for r in results), [r.reason for r in results]
    mark = process.mark()
    assert not client.by_id(Transition.TRANSITION_CONFIGURE)      # the wrong path, read at configure
    assert process.wait_line("does not exist", mark, 10.0), _tail(process, mark)
    # The path is put right without a restart.
    assert all(r.successful for r in rig.set_parameters(process.fqn, {"backend": "sgbm", "weights": ""}))
    assert client.by_id(Transition.TRANSITION_CONFIGURE)
    [result] = rig.set_parameters(process.fqn, {"queue_size": 7})  # configured: refused
    assert not result.successful and "while unconfigured" in result.reason
    assert client.by_id(Transition.TRANSITION_CLEANUP)
    assert all(r.successful for r in rig.set_parameters(process.fqn, {"queue_size": 7}))
    assert process.alive() and not process.tracebacks(mark), _tail(process, mark)


@pytest.mark.timeout(120)
def test_lifecycle_every_transition_id_in_every_state(lifecycle):
    """Ids a state does not have get success False (rclpy 7.1 raised in the service: exit 1)."""
    process, rig, client = lifecycle
    mark = process.mark()
    for state in (State.PRIMARY_STATE_UNCONFIGURED, State.PRIMARY_STATE_INACTIVE, State.PRIMARY_STATE_ACTIVE):
        _drive(client, state)
        for transition_id in _TRANSITION_IDS:
            if transition_id in _AVAILABLE[state]:
                continue
            assert not client.by_id(transition_id), (state, transition_id)
            assert process.alive(), (state, transition_id, _tail(process, mark))
            assert client.state() == state, (state, transition_id)
    assert process.warnings_since(mark, "refused: state unconfigured has only configure (1)")
    assert not process.tracebacks(mark), _tail(process, mark)


@pytest.mark.timeout(90)
def test_lifecycle_one_camera_and_status_without_clock(lifecycle):
    process, rig, client = lifecycle
    _drive(client, State.PRIMARY_STATE_ACTIVE)
    assert rig.wait_connected(process), process.output()[-3000:]
    mark = process.mark()
    _one_side("left")(rig)
    assert process.alive() and not process.tracebacks(mark), _tail(process, mark)
    assert process.warnings_since(mark, f"{LIFECYCLE_NS}/right/image_rect: no images from the right")
    assert rig.recovery_s() is not None
    # use_sim_time and no /clock: the status line still comes (housekeeping runs on the steady clock).
    assert process.wait_line("status: input", mark, 3.0), _tail(process, mark)


@pytest.mark.timeout(60)
def test_lifecycle_node_stops_cleanly(lifecycle):
    process, _, client = lifecycle
    mark = process.mark()
    _drive(client, State.PRIMARY_STATE_ACTIVE)
    assert client.by_id(Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert client.state() == State.PRIMARY_STATE_FINALIZED
    for transition_id in _TRANSITION_IDS:                 # finalized has no transition at all
        assert not client.by_id(transition_id) and process.alive(), transition_id
    assert client.state() == State.PRIMARY_STATE_FINALIZED
    assert process.stop() == 0, _tail(process, mark)
    assert not process.tracebacks(), process.output()[-3000:]
    assert not [line for line in process.since(mark) if "Failed to publish log message" in line], \
        _tail(process, mark)
