"""depth_node worker and log details: the shutdown race, the throttled recovery line, one-off input
remarks logged, the camera_info wait bound."""

import threading
import time

import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher  # noqa: E402
from ccnext_ros.depth_node import DepthNode, LatestMailbox  # noqa: E402
from ccnext_ros.processor import InputError  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = 1_000_000_000


class _Logger:
    def __init__(self):
        self.infos, self.warnings = [], []

    def info(self, message):
        self.infos.append(message)

    def warning(self, message):
        self.warnings.append(message)


def _node(ros_context, **params):
    backend = SgbmMatcher(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
    overrides = [Parameter(k, value=v) for k, v in {"status_period_s": 0.0, **params}.items()]
    return DepthNode(context=ros_context, backend=backend, parameter_overrides=overrides)


def _a_pair(node, stamp_ns=SECOND):
    for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp_ns), strict=True):
        node.processor.add_info(side, info)
    left, right = scene.pair_msgs(stamp_ns)
    node.processor.add_image("left", left, 1)
    return node.processor.add_image("right", right, 2)


class _TornDownAfterGet(LatestMailbox):
    """Hands the worker one pair, then the node is torn down before the worker looks at its
    publishers: the race of destroy_node / SIGINT against a pair just taken from the mailbox."""

    def __init__(self, node, pair):
        super().__init__()
        self.node, self.pair = node, pair

    def get(self, timeout=None):
        pair, self.pair = self.pair, None
        if pair is None:
            return None
        for publisher in list(self.node.publishers):
            self.node.destroy_publisher(publisher)
        self.close()
        return pair


def test_worker_survives_teardown_between_get_and_selection(ros_context):
    node = _node(ros_context)
    try:
        node._mailbox.close()
        node._worker.join(10.0)      # stop the real worker; run its body here instead
        pair = _a_pair(node)
        with pytest.raises(Exception, match="destruction was requested|Destroyable|invalid"):
            node._pub_depth.destroy()
            node._pub_depth.get_subscription_count()   # what _selection() meets in the race
        node._mailbox = _TornDownAfterGet(node, pair)
        errors = []
        worker = threading.Thread(target=node._work)
        previous, threading.excepthook = threading.excepthook, errors.append
        try:
            worker.start()
            worker.join(10.0)
        finally:
            threading.excepthook = previous
        assert not worker.is_alive() and errors == [] and not node.warnings
    finally:
        node.destroy_node()


def test_recovery_line_is_throttled_like_the_warnings(ros_context):
    node = _node(ros_context, warning_throttle_s=60.0)
    try:
        logger = _Logger()
        node.get_logger = lambda: logger
        for _ in range(3):  # a looping bag: a warning, then good pairs, every loop
            node._warn(InputError("left/image_rect", "non-monotonic stamps: stamp went back", "stamp"))
            node._log_recovery()
            node._log_recovery()
        assert logger.infos == ["input is good again: depth published"]
        node._last_recovery_log -= 61.0           # the throttle period has passed
        node._warn(InputError("left/image_rect", "non-monotonic stamps: stamp went back", "stamp"))
        node._log_recovery()
        assert logger.infos == ["input is good again: depth published"] * 2
        node._log_recovery()                      # healthy all along: nothing to say
        assert len(logger.infos) == 2
    finally:
        node.destroy_node()


def test_input_remarks_are_logged_and_the_info_wait_is_bounded(ros_context):
    node = _node(ros_context, sync_slop=3.0)
    try:
        assert node._info_wait_s == 0.5           # sync_slop bounded to half a second
        logger = _Logger()
        node.processor._notify = logger.warning   # in place of the node's logger
        left, right = scene.camera_info_msgs(SECOND)
        left.d = [0.1, 0.0, 0.0, 0.0, 0.0]
        node._on_info("left", left)
        node._on_info("left", left)
        assert len(logger.warnings) == 1 and "unrectified camera" in logger.warnings[0]
    finally:
        node.destroy_node()
    quick = _node(ros_context)
    try:
        assert quick._info_wait_s == 0.05         # default sync_slop 0.02 s: the small fixed floor
    finally:
        quick.destroy_node()


class _BrokenPoll(DepthNode):
    """A node whose graph poll (a housekeeping timer, every second) has a bug."""

    calls = 0

    def _poll_publishers(self):
        type(self).calls += 1
        raise RuntimeError("a bug in the graph poll")


@pytest.mark.timeout(60)
def test_an_exception_in_a_timer_is_logged_throttled_and_the_node_goes_on(ros_context):
    from rclpy.executors import SingleThreadedExecutor

    backend = SgbmMatcher(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
    node = _BrokenPoll(context=ros_context, backend=backend, parameter_overrides=[
        Parameter("status_period_s", value=0.0), Parameter("warning_throttle_s", value=60.0),
        Parameter("use_sim_time", value=True)])   # and no /clock: the timers run all the same
    logger = _Logger()
    node.get_logger = lambda: logger
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 3.5
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)   # the exception must not come out here
        assert _BrokenPoll.calls >= 3
        internal = [w for w in logger.warnings if "internal error" in w]
        assert len(internal) == 1 and "RuntimeError: a bug in the graph poll" in internal[0]
        assert node.warning_counts["internal"] == _BrokenPoll.calls
    finally:
        executor.shutdown()
        node.destroy_node()
