"""Transport diagnosis (ccnext_ros.transport_diagnosis): lost in transport vs stamps that differ."""

import pytest

from ccnext_ros.transport_diagnosis import InputContext, InputMonitor

MS = 1_000_000
PERIOD = 200 * MS   # a 5 Hz camera


def _feed(monitor, count=20, lose=(), offset_ns=0, lost_side="right"):
    for i in range(count):
        stamp = 1000 * 10**9 + i * PERIOD
        if not (lost_side == "left" and i in lose):
            monitor.image("left", stamp)
        if not (lost_side == "right" and i in lose):
            monitor.image("right", stamp + offset_ns)


def test_clean_input_has_no_diagnosis():
    monitor = InputMonitor()
    _feed(monitor)
    assert monitor.diagnose() == []
    evidence = monitor.evidence("left")
    assert (evidence.received, evidence.expected, evidence.period_ns) == (20, 20, PERIOD)
    assert evidence.partnered == 20 and evidence.no_partner == evidence.offset_partner == 0


def test_missing_partners_are_lost_in_transport():
    monitor = InputMonitor()
    _feed(monitor, lose=range(2, 20, 3))   # every third right image lost
    right, left = monitor.evidence("right"), monitor.evidence("left")
    assert right.missing == 6 and right.received == 14 and right.period_ns == PERIOD
    assert left.no_partner == 6 and left.partnered == 14
    (diagnosis,) = monitor.diagnose(InputContext(subscription_reliability="best_effort",
                                                 publishers_offer="reliable", image_bytes=1_397_250))
    assert diagnosis.kind == "transport"
    assert "right received 14 of ~20" in diagnosis.message and "stamps 200 ms apart" in diagnosis.message
    assert "set image_qos_reliability auto (default) or reliable" in diagnosis.message
    assert "a stereo pair of 2.7 MiB exceeds Fast DDS's default 512 KiB" in diagnosis.message
    assert "FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA" in diagnosis.message
    assert monitor.diagnose() == []          # nothing new since: no repeat
    _feed(monitor, lose=range(2, 20, 3))     # new evidence: diagnosed again
    assert [d.kind for d in monitor.diagnose()] == ["transport"]


def test_small_images_from_best_effort_publishers_get_other_advice():
    monitor = InputMonitor()
    _feed(monitor, lose=range(1, 20, 2), lost_side="left")
    (diagnosis,) = monitor.diagnose(InputContext(publishers_offer="best_effort", image_bytes=200_000))
    assert "a publisher is best effort" in diagnosis.message and "LARGE_DATA" not in diagnosis.message


def test_heavy_loss_on_one_side_takes_the_period_of_the_other():
    monitor = InputMonitor()
    _feed(monitor, lose=[i for i in range(20) if i % 4])   # right keeps every fourth image
    right = monitor.evidence("right")
    assert right.period_ns == PERIOD and right.received == 5 and right.expected == 17


def test_middleware_lost_events_alone_are_a_diagnosis():
    monitor = InputMonitor()
    _feed(monitor)
    monitor.lost("left", 1)      # one message lost (e.g. while a subscription was re-created): no verdict
    assert monitor.diagnose() == []
    monitor.lost("left", 3)
    (diagnosis,) = monitor.diagnose()
    assert diagnosis.kind == "transport" and "3 reported lost by the middleware" in diagnosis.message
    assert monitor.evidence("left").lost_events == 0   # counted per diagnosis


def test_losses_before_the_first_image_size_the_pair_from_camera_info():
    # Measured in CI: a best-effort 1242x375 camera on 512 KiB segments; the middleware reported
    # lost samples before any image reached the node, and the advice left out the segment size.
    monitor = InputMonitor()
    monitor.lost("left", 3)
    monitor.lost("right", 3)
    context = InputContext(publishers_offer="best_effort", info_pixels=1242 * 375)
    (diagnosis,) = monitor.diagnose(context)
    assert "a stereo pair of at least 0.9 MiB (camera_info's size" in diagnosis.message
    assert "FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA" in diagnosis.message
    monitor.lost("left", 3)
    (small,) = monitor.diagnose(InputContext(publishers_offer="best_effort", info_pixels=320 * 240))
    assert "LARGE_DATA" not in small.message   # 150 KiB a pair: the segment is not the cause


@pytest.mark.parametrize("approximate, slop, fix", [
    (False, 0.02, "set approximate_sync true and sync_slop >= 0.023"),
    (True, 0.005, "sync_slop 0.005 s is smaller than that; set sync_slop >= 0.023"),
])
def test_partners_at_an_offset_are_stamps_that_differ(approximate, slop, fix):
    monitor = InputMonitor(approximate=approximate, slop_s=slop)
    _feed(monitor, offset_ns=15 * MS)
    (diagnosis,) = monitor.diagnose(InputContext(approximate_sync=approximate, sync_slop_s=slop))
    assert diagnosis.kind == "stamps" and diagnosis.offset_ms == pytest.approx(15.0)
    assert "partner +15.0 ms away" in diagnosis.message and fix in diagnosis.message


def test_an_offset_within_the_slop_pairs():
    monitor = InputMonitor(approximate=True, slop_s=0.02)
    _feed(monitor, offset_ns=15 * MS)
    assert monitor.diagnose() == []


def test_few_images_and_a_loop_give_no_verdict():
    monitor = InputMonitor()
    _feed(monitor, count=3, lose=(1,))
    assert monitor.diagnose() == []     # one missing image is not evidence yet
    _feed(monitor, count=20, lose=range(0, 20, 2))
    monitor.image("left", 5)             # the stamps went back (bag loop): history starts afresh
    assert monitor.evidence("left").received == 1 and monitor.evidence("right").received == 0
    assert monitor.diagnose() == []


@pytest.mark.parametrize("silent", ["left", "right"])
def test_one_camera_only_is_its_own_diagnosis(silent):
    monitor = InputMonitor()
    heard = "right" if silent == "left" else "left"
    for n in range(10):
        monitor.image(heard, n * PERIOD)
    assert monitor.evidence(silent).received == 0      # no IndexError on the empty side
    found = monitor.diagnose()
    assert [(d.kind, d.side) for d in found] == [("one_camera", silent)]
    assert f"no images from the {silent} camera" in found[0].message
    assert monitor.diagnose() == []                    # nothing new, nothing repeated


def test_a_camera_that_stops_is_one_camera_only():
    monitor = InputMonitor()
    for n in range(10):
        monitor.image("left", n * PERIOD)
        monitor.image("right", n * PERIOD)
    assert monitor.diagnose() == []
    for n in range(10, 20):                            # the right driver died
        monitor.image("left", n * PERIOD)
    assert [(d.kind, d.side) for d in monitor.diagnose()] == [("one_camera", "right")]


def test_cameras_that_restart_together_lost_nothing_in_transport():
    monitor = InputMonitor()
    for n in list(range(20)) + list(range(50, 70)):   # both drivers down for 6 s, then back
        monitor.image("left", n * PERIOD)
        monitor.image("right", n * PERIOD)
    assert monitor.diagnose() == []
    lossy = InputMonitor()                             # the same gap in one camera only is a loss
    for n in range(70):
        if not 20 <= n < 50:
            lossy.image("left", n * PERIOD)
        lossy.image("right", n * PERIOD)
    assert [d.kind for d in lossy.diagnose()] == ["transport"]
