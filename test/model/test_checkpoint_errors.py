"""A file that is not a checkpoint: one clear line, never torch's advice to pass weights_only=False."""

import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from ccnext_core.errors import CheckpointError  # noqa: E402
from ccnext_core.model.checkpoint import load_model  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


class _Arbitrary:
    """A pickled class: what a weights_only load refuses."""


def _bad_files(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("these are not weights\n")
    objects = tmp_path / "objects.pt"
    torch.save({"model": _Arbitrary()}, objects)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(objects.read_bytes()[:100])
    return {text: "it is not a checkpoint", objects: "it holds pickled Python objects",
            truncated: "the zip archive is damaged or truncated"}


def test_not_a_checkpoint_is_one_line_without_weights_only_advice(tmp_path, recwarn):
    for path, reason in _bad_files(tmp_path).items():
        with pytest.raises(CheckpointError) as info:
            load_model(path)
        message = str(info.value)
        assert message.startswith(f"cannot read {path} as a torch weights file: {reason}")
        assert "\n" not in message and "weights_only" not in message and "\x1b" not in message
    assert not [w for w in recwarn if "pickle protocol" in str(w.message)]


@pytest.mark.ros
@pytest.mark.slow   # a node process that imports torch: several seconds on 2 loaded cores
@pytest.mark.timeout(60)
def test_node_with_a_text_file_as_weights_exits_with_one_error_line(tmp_path):
    weights = tmp_path / "weights.pt"
    weights.write_text("not a checkpoint\n")
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", "-p",
                             f"weights:={weights}"], capture_output=True, text=True, timeout=50, cwd=REPO)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 1 and "Traceback" not in result.stderr and "weights_only" not in result.stderr
    assert lines == [f"error: cannot read {weights} as a torch weights file: it is not a checkpoint "
                     "(torch.save writes a zip archive)"], result.stderr
