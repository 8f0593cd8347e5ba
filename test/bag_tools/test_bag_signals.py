"""Ctrl-C and SIGTERM on every `ccnext-bag` tool: exit 128 + signal, one note, no traceback, output closed;
and the recorder's refusal of bad arguments before it creates anything.

Each test runs the tool as a subprocess (the DDS environment of conftest.py is inherited), waits
until it is working, sends the signal and checks the exit code, stderr and the output bag.
"""

import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ccnext_core.bags.io import BagReader

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _start(args: list[str], ignore_sigint: bool = False) -> subprocess.Popen:
    # nohup and shell background jobs start a program with SIGINT ignored; Python keeps SIG_IGN
    preexec = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None
    return subprocess.Popen([sys.executable, "-m", "ccnext_ros.bag.cli", *args], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=preexec,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _wait_for_line(process: subprocess.Popen, pattern: str, timeout: float = 60.0) -> list[str]:
    """Read stderr until a line matches the regular expression ``pattern``; returns the lines read."""
    lines = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([process.stderr], [], [], 0.1)
        if ready:
            line = process.stderr.readline()
            if not line:  # exited
                break
            lines.append(line)
            if re.search(pattern, line):
                return lines
    process.kill()
    rest = process.communicate()[1]
    raise AssertionError(f"no {pattern!r} on stderr (exit {process.returncode}): {''.join(lines) + rest}")


def _signal_and_check(process: subprocess.Popen, sig: int, out: Path | None, before: list[str]) -> str:
    process.send_signal(sig)
    try:
        _, rest = process.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    err = "".join(before) + rest
    assert process.returncode == EXIT_CODES[sig], err
    assert "Traceback" not in err and "RCLError" not in err, err
    note = err.strip().splitlines()[-1]
    expected = f"interrupted by {signal.Signals(sig).name}"
    if out is not None:
        expected += f"; {out} is closed and readable"
    assert note == expected, err
    if out is not None:
        with BagReader(out) as reader:
            assert reader.damage is None
    return err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_process_interrupted_closes_the_output(tmp_path, sig):
    out = tmp_path / "out"
    # without --quiet and without a terminal, progress comes as a line per 10 %
    process = _start(["process", str(SAMPLE), "-o", str(out), "--params-file", str(PARAMS), "--outputs",
                      "depth", "--include-input"])
    before = _wait_for_line(process, r"messages, [1-9]\d* pairs")
    _signal_and_check(process, sig, out, before)
    with BagReader(out) as reader:
        counts = {t.topic: t.count for t in reader.topics}
    assert 0 < counts["/stereo/depth"] < 20  # stopped in the middle, what was done is kept


def test_convert_interrupted_closes_the_output(tmp_path):
    import cv2
    import numpy as np

    folder = tmp_path / "pairs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    for i in range(150):
        for side in ("left", "right"):
            cv2.imwrite(str(folder / f"{i:03d}_{side}.png"), np.roll(image, i, axis=1))
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 200.0\ncx: 159.5\ncy: 119.5\nbaseline: 0.1\n")
    out = tmp_path / "out"
    process = _start(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(out),
                      "--compress", "png"])
    deadline = time.monotonic() + 60
    while not any(out.glob("*.mcap")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.01)
    _signal_and_check(process, signal.SIGINT, out, [])
    with BagReader(out) as reader:
        written = {t.topic: t.count for t in reader.topics}.get("/stereo/left/image_rect/compressed", 0)
    assert written < 150


@pytest.mark.ros
@pytest.mark.parametrize(("sig", "ignore_sigint"),
                         [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, False)])
def test_play_interrupted_exits_cleanly(sig, ignore_sigint):
    process = _start(["play", str(SAMPLE), "--loop", "--rate", "4", "--topics", "/stereo/left/camera_info"],
                     ignore_sigint=ignore_sigint)
    before = _wait_for_line(process, "playing 1 topics")
    time.sleep(1.0)  # publishing
    err = _signal_and_check(process, sig, None, before)
    assert "published" in err


@pytest.mark.ros
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_record_interrupted_closes_the_bag(tmp_path, sig):
    out = tmp_path / "rec"
    process = _start(["record", "-o", str(out), "/nobody"])
    deadline = time.monotonic() + 60
    while not out.exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)  # spinning
    err = _signal_and_check(process, sig, out, [])
    assert "recorded 0 messages" in err


@pytest.mark.parametrize("duration", ["-1", "0"])
def test_record_refuses_a_non_positive_duration(tmp_path, duration):
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "record", "-o", str(tmp_path / "o"),
                             "/x", "--duration", duration],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == f"error: --duration must be > 0, got {float(duration):g}"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("topic", "text"), [("/a b", "/a b: not a valid topic name (Invalid topic name:"),
                                             ("~/x", "~/x: private (~) topic names")])
def test_record_refuses_invalid_topic_names(tmp_path, topic, text):
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "record", "-o", str(tmp_path / "o"),
                             topic, "--duration", "1"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {text}"), result.stderr
    assert not (tmp_path / "o").exists()
