"""Newcomer docs and shipped views that were found misleading (issue 17): checked against the code."""

import re
from pathlib import Path

import yaml

from ccnext_core.bags.io import BagReader, deserialize

REPO = Path(__file__).resolve().parents[2]


def _sample_frame_id() -> str:
    with BagReader(REPO / "bags" / "synthetic_stereo") as reader:
        return deserialize(next(iter(reader.messages(["/stereo/left/image_rect"])))).header.frame_id


def test_the_rviz_config_views_the_sample_outputs_in_their_optical_frame():
    view = yaml.safe_load((REPO / "config" / "depth.rviz").read_text())
    manager = view["Visualization Manager"]
    assert manager["Global Options"]["Fixed Frame"] == _sample_frame_id()
    topics = {d["Class"]: d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    # the Image display shows depth/color, the set-up-free topic the docs recommend (issue 26)
    assert topics == {"rviz_default_plugins/Image": "/stereo/depth/color",
                      "rviz_default_plugins/PointCloud2": "/stereo/points2"}
    docs = (REPO / "docs" / "DEPTH_NODE.md").read_text()
    assert "config/depth.rviz" in docs and "publishes no TF" in docs
    assert f"--child-frame-id {_sample_frame_id()}" in docs      # the static_transform_publisher line
    assert 'glob("config/*.rviz")' in (REPO / "setup.py").read_text()


def test_training_docs_say_bag_training_takes_approximate_sync_and_give_epochs():
    text = (REPO / "docs" / "TRAINING.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `bag` |"))
    assert "--approximate-sync" in row and "**exact**" not in row
    examples = re.findall(r"^ccnext-train .*?(?<!\\)$", re.sub(r"\\\n\s+", " ", text), re.M)
    assert examples and all("--epochs" in line for line in examples), examples


def test_gpu_train_says_its_default_output_is_in_the_repository_root():
    head = (REPO / "scripts" / "gpu_train.sh").read_text().split("set -euo")[0]
    assert "repository root" in head and "OUT=DIR" in head
    assert 'cd "$(dirname "$0")/.."' in (REPO / "scripts" / "gpu_train.sh").read_text()   # why it is the root


def test_cpu_timings_quoted_for_newcomers_are_in_the_benchmarks():
    """The 'What to expect on a CPU' table quotes measured figures only: each is in BENCHMARKS.md."""
    depth_node = (REPO / "docs" / "DEPTH_NODE.md").read_text()
    section = depth_node.split("## What to expect on a CPU")[1].split("\n## ")[0]
    benchmarks = (REPO / "docs" / "BENCHMARKS.md").read_text()
    figures = re.findall(r"(\d+) ms", section)
    assert len(figures) >= 7
    for figure in figures:
        assert re.search(rf"\b{figure}\b", benchmarks), figure
    assert "BENCHMARKS.md#precision-and-runtime-what-runs-where" in section and "bf16" in section


def test_the_weights_snippet_gets_its_inputs_from_ccnext_core():
    text = (REPO / "docs" / "WEIGHTS.md").read_text()
    assert "iter_stereo_frames" in text and "read_kitti_cam_to_cam" in text
    from ccnext_core.bags.io import iter_stereo_frames  # the snippet's first form runs as written

    frame = next(iter_stereo_frames(str(REPO / "bags" / "synthetic_stereo")))
    assert frame.left.shape[2] == 3 and frame.left_info is not None


def test_the_lifecycle_and_live_parameter_sections_say_no_daemon_may_need_a_second_try():
    text = (REPO / "docs" / "DEPTH_NODE.md").read_text()
    for heading in ("## Lifecycle node", "## Live parameters"):
        section = text.split(heading)[1].split("\n## ")[0]
        assert "--no-daemon" in section and "second" in section, heading
