"""`ccnext-bag process --rigs`: the stereo rigs of one bag in one pass, each rig's outputs under its
namespace and equal to a single-rig run over that rig's topics (sgbm: bit for bit)."""

import numpy as np
import pytest

pytest.importorskip("rclpy")

from ccnext_core.bags.io import BagReader, BagWriter, camera_info_msg, image_msg, serialize  # noqa: E402
from ccnext_core.scenes.sample import SceneConfig, camera_infos  # noqa: E402
from ccnext_ros.bag.cli import main  # noqa: E402

# Two rigs with their own size, calibration and disparity.
RIGS = {"front": (SceneConfig(width=96, height=48, fx=60.0, fy=60.0, cx=47.5, cy=23.5, baseline=0.1), 6),
        "rear": (SceneConfig(width=80, height=40, fx=50.0, fy=50.0, cx=39.5, cy=19.5, baseline=0.2), 9)}
FRAMES = 5
PARAMS = ["--param", "disparity_range=16", "--param", "correlation_window_size=5"]


def _write_bag(path, frames=FRAMES):
    rng = np.random.default_rng(11)
    with BagWriter(path) as bag:
        for i in range(frames):
            stamp = 1_000_000_000 + i * 100_000_000
            for k, (rig, (scene, disparity)) in enumerate(RIGS.items()):
                left_info, right_info = camera_infos(scene, frame_ids=(f"{rig}_left", f"{rig}_right"))
                left = rng.integers(0, 256, (scene.height, scene.width, 3), dtype=np.uint8)
                right = np.roll(left, -disparity, axis=1)
                msgs = ((f"/{rig}/left/camera_info", camera_info_msg(left_info, stamp)),
                        (f"/{rig}/right/camera_info", camera_info_msg(right_info, stamp)),
                        (f"/{rig}/left/image_rect", image_msg(left, "rgb8", stamp, f"{rig}_left")),
                        (f"/{rig}/right/image_rect", image_msg(right, "rgb8", stamp, f"{rig}_right")))
                for j, (topic, msg) in enumerate(msgs):
                    bag.write(topic, stamp + 1000 * (4 * k + j), serialize(msg), msg.__msgtype__)
    return path


def _messages(path):
    """{topic: [(log time, rclpy message)]}: compared as messages, since CDR's alignment padding is
    not zeroed by the serializer (equal messages can differ in those bytes)."""
    from rclpy.serialization import deserialize_message

    from ccnext_ros.bag.process import message_class

    with BagReader(path) as reader:
        found = {}
        for raw in reader.messages():
            msg = deserialize_message(bytes(raw.data), message_class(raw.msgtype))
            found.setdefault(raw.topic, []).append((raw.log_time_ns, msg))
        return found


def test_rigs_auto_equals_one_single_rig_run_per_rig(tmp_path, capsys):
    bag = _write_bag(tmp_path / "in")
    both_out = tmp_path / "both"
    assert main(["process", str(bag), "-o", str(both_out), "--rigs", "auto", "--quiet", *PARAMS]) == 0
    printed = capsys.readouterr().out
    assert "rig front: 5 pairs" in printed and "rig rear: 5 pairs" in printed
    both = _messages(both_out)
    for rig in RIGS:
        single = tmp_path / f"only_{rig}"
        topics = ["--left-image", f"/{rig}/left/image_rect", "--right-image", f"/{rig}/right/image_rect",
                  "--left-info", f"/{rig}/left/camera_info", "--right-info", f"/{rig}/right/camera_info"]
        assert main(["process", str(bag), "-o", str(single), "--quiet", *topics, *PARAMS]) == 0
        alone = _messages(single)
        assert sorted(alone) == [f"/{rig}/{name}" for name in ("depth", "depth/camera_info", "disparity",
                                                               "points2")]
        for topic, messages in alone.items():
            assert len(messages) == FRAMES and both[topic] == messages, topic
    assert sorted(both) == sorted(f"/{rig}/{name}" for rig in RIGS
                                  for name in ("depth", "depth/camera_info", "disparity", "points2"))


def test_named_rigs_take_their_params_file_overrides(tmp_path, capsys):
    bag = _write_bag(tmp_path / "in")
    params = tmp_path / "rigs.yaml"
    params.write_text("depth_node:\n  ros__parameters:\n    rigs: [front, rear]\n    disparity_range: 16\n"
                      "    correlation_window_size: 5\n    rear:\n      depth_encoding: 16UC1\n")
    out = tmp_path / "rear_only"
    assert main(["process", str(bag), "-o", str(out), "--rigs", "rear", "--quiet",
                 "--params-file", str(params), "--outputs", "depth"]) == 0
    found = _messages(out)
    assert sorted(found) == ["/rear/depth", "/rear/depth/camera_info"]
    assert {msg.encoding for _, msg in found["/rear/depth"]} == {"16UC1"}
    assert main(["process", str(bag), "-o", str(tmp_path / "x"), "--rigs", "left", "--quiet"]) == 2
    error = capsys.readouterr().err
    assert "no stereo rig 'left' (rigs found: front (/front), rear (/rear))" in error
    params.write_text(params.read_text() + "    front:\n      temporal_alpha: 0.5\n")
    split = ["--split-seconds", "1", "--params-file", str(params)]
    assert main(["process", str(bag), "-o", str(tmp_path / "y"), "--rigs", "auto", *split]) == 2
    error = capsys.readouterr().err
    assert "rig front: " in error and "--split-seconds would not equal the serial run" in error, error


@pytest.mark.timeout(180)
def test_rigs_with_jobs_over_several_bags_equal_the_one_bag_run_and_resume(tmp_path, capsys):
    inputs = tmp_path / "bags"
    inputs.mkdir()
    for name in ("a", "b"):
        _write_bag(inputs / name)
    alone = tmp_path / "alone"
    assert main(["process", str(inputs / "a"), "-o", str(alone), "--rigs", "auto", "--quiet", *PARAMS]) == 0
    out = tmp_path / "fleet"
    assert main(["process", str(inputs), "-o", str(out), "--rigs", "auto", "--jobs", "2", "--quiet",
                 *PARAMS]) == 0
    expected = _messages(alone)
    for name in ("a", "b"):   # the same generator: both bags hold the same messages
        assert _messages(out / name) == expected, name
    manifest = (out / "manifest.jsonl").read_text()
    capsys.readouterr()
    assert main(["process", str(inputs), "-o", str(out), "--rigs", "auto", "--quiet", *PARAMS]) == 0
    assert (out / "manifest.jsonl").read_text() == manifest   # resumed: nothing redone
    # other rigs are other settings: processed again, not taken for the run above
    assert main(["process", str(inputs), "-o", str(out), "--rigs", "rear", "--quiet", *PARAMS]) == 0
    assert sorted(_messages(out / "a")) == ["/rear/depth", "/rear/depth/camera_info", "/rear/disparity",
                                            "/rear/points2"]


def test_ccnext_rigs_go_through_batched_forwards_and_match_single_runs(tmp_path, random_checkpoint):
    pytest.importorskip("torch")
    from ccnext_core.bags.io import StereoTopics
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.conversions import image_to_array
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import OutputSelection

    class Counting(CCNeXtBackend):
        batches: list = []

        def compute_batch(self, lefts, rights):
            self.batches.append(len(lefts))
            return super().compute_batch(lefts, rights)

    bag = _write_bag(tmp_path / "in")
    config = build_config({"backend": "ccnext", "weights": str(random_checkpoint), "input_width": 96,
                           "input_height": 64, "precision": "fp32", "device": "cpu", "max_batch": 0})
    backend = Counting(load_model(random_checkpoint), 96, 64, "cpu", "fp32")
    selection = OutputSelection(depth=False, disparity=True, points=False)
    summary = process_bag(bag, tmp_path / "both", config, outputs=selection, backend=backend, progress=False,
                          rigs="auto")
    assert summary.pairs == 2 * FRAMES and {r: s.pairs for r, s in summary.rigs.items()} == {
        "front": FRAMES, "rear": FRAMES}
    assert backend.batches and max(backend.batches) == 2   # front and rear in one forward
    both = _messages(tmp_path / "both")
    for rig in RIGS:
        topics = StereoTopics(*(f"/{rig}/{name}" for name in ("left/image_rect", "right/image_rect",
                                                             "left/camera_info", "right/camera_info")))
        process_bag(bag, tmp_path / rig, config, topics, selection, backend=backend, progress=False)
        alone = _messages(tmp_path / rig)[f"/{rig}/disparity"]
        together = both[f"/{rig}/disparity"]
        assert [t for t, _ in alone] == [t for t, _ in together]
        for (_, a), (_, b) in zip(alone, together, strict=True):
            da, db = image_to_array(a.image), image_to_array(b.image)
            assert np.array_equal(np.isnan(da), np.isnan(db))
            assert np.nanmax(np.abs(da - db)) <= 1e-4


def test_ccnext_rigs_with_max_batch_1_take_turns_and_equal_the_batched_run(tmp_path, random_checkpoint):
    pytest.importorskip("torch")
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.conversions import image_to_array
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import OutputSelection

    class Counting(CCNeXtBackend):
        def compute_batch(self, lefts, rights):
            self.batches.append(len(lefts))
            return super().compute_batch(lefts, rights)

    bag = _write_bag(tmp_path / "in")
    selection = OutputSelection(depth=False, disparity=True, points=False)
    disparities = {}
    for max_batch in (0, 1, 2):
        config = build_config({"backend": "ccnext", "weights": str(random_checkpoint), "input_width": 96,
                               "input_height": 64, "precision": "fp32", "device": "cpu",
                               "max_batch": max_batch})
        backend = Counting(load_model(random_checkpoint), 96, 64, "cpu", "fp32")
        backend.batches = []
        summary = process_bag(bag, tmp_path / f"cap{max_batch}", config, outputs=selection, backend=backend,
                              progress=False, rigs="auto")
        assert {r: s.pairs for r, s in summary.rigs.items()} == {"front": FRAMES, "rear": FRAMES}
        # 1: one pair per forward (the rigs one after another); 0 and 2: front and rear together
        assert max(backend.batches, default=1) == (1 if max_batch == 1 else 2), (max_batch, backend.batches)
        found = _messages(tmp_path / f"cap{max_batch}")
        disparities[max_batch] = {rig: [(t, image_to_array(m.image)) for t, m in found[f"/{rig}/disparity"]]
                                  for rig in RIGS}
    for max_batch in (1, 2):
        for rig in RIGS:
            capped, uncapped = disparities[max_batch][rig], disparities[0][rig]
            assert [t for t, _ in capped] == [t for t, _ in uncapped]
            for (_, a), (_, b) in zip(capped, uncapped, strict=True):
                assert np.array_equal(np.isnan(a), np.isnan(b))
                assert np.nanmax(np.abs(a - b)) <= 1e-5


def test_max_batch_from_the_command_line_and_refused_per_rig(tmp_path, capsys, random_checkpoint):
    bag = _write_bag(tmp_path / "in")
    ccnext = ["--backend", "ccnext", "--weights", str(random_checkpoint), "--param", "input_width=96",
              "--param", "input_height=64", "--param", "precision=fp32", "--param", "device=cpu"]
    assert main(["process", str(bag), "-o", str(tmp_path / "one"), "--rigs", "auto", "--quiet", *ccnext,
                 "--param", "max_batch=1"]) == 0
    assert "rig front: 5 pairs" in capsys.readouterr().out
    params = tmp_path / "rigs.yaml"
    params.write_text("depth_node:\n  ros__parameters:\n    rigs: [front, rear]\n"
                      "    rear:\n      max_batch: 2\n")
    assert main(["process", str(bag), "-o", str(tmp_path / "two"), "--rigs", "auto", "--quiet", *ccnext,
                 "--params-file", str(params)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "rear.max_batch" in err[0], err


@pytest.mark.timeout(180)
def test_rigs_split_into_ranges_equal_the_serial_run(tmp_path, capsys):
    bag = _write_bag(tmp_path / "long", frames=35)   # 3.5 s at 10 Hz: four 1 s ranges
    serial, split = tmp_path / "serial", tmp_path / "split"
    assert main(["process", str(bag), "-o", str(serial), "--rigs", "auto", "--quiet", *PARAMS]) == 0
    assert main(["process", str(bag), "-o", str(split), "--rigs", "auto", "--quiet", "--split-seconds", "1",
                 "--jobs", "2", *PARAMS]) == 0
    assert _messages(split) == _messages(serial)
    with BagReader(serial) as a, BagReader(split) as b:   # declared in the same order
        assert [t.topic for t in a.topics] == [t.topic for t in b.topics]
    assert sum(len(m) for m in _messages(split).values()) == 2 * 4 * 35


def test_max_batch_leaves_the_manifest_hash_unchanged():
    from ccnext_ros.bag.fleet import FleetSettings
    from ccnext_ros.params import default_values

    values = default_values()
    before = {k: v for k, v in values.items() if k != "max_batch"}   # the parameters before max_batch
    # a manifest written before max_batch existed still resumes, and the cap (scheduling only: batched
    # ccnext within 1e-5 px of unbatched) does not redo finished outputs
    assert FleetSettings(values).params_hash() == FleetSettings(before).params_hash()
    assert (FleetSettings({**values, "max_batch": 3}, rigs="auto").params_hash()
            == FleetSettings(values, rigs="auto").params_hash())
