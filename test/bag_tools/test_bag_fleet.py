"""`ccnext-bag process` over many bags: inputs, manifest and resume, --jobs, --split-seconds, signals."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from fleet_bags import SAMPLE, SGBM_PARAMS, bag_messages, write_long_bag

from ccnext_ros.bag.fleet import (
    FleetError,
    InputReport,
    Manifest,
    ManifestEntry,
    expand_inputs,
    output_complete,
    output_names,
    progress_line,
    summary_table,
    thread_plan,
)
from ccnext_ros.bag.ranges import TimeWindow, WindowGate, split_windows

pytest.importorskip("rclpy")

from ccnext_ros.bag.cli import main  # noqa: E402

CLI = [sys.executable, "-m", "ccnext_ros.bag.cli"]


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    return write_long_bag(tmp_path_factory.mktemp("long") / "drive_long")


@pytest.fixture(scope="module")
def serial_long(long_bag, tmp_path_factory):
    """The long bag processed by the plain one-bag command: the reference."""
    out = tmp_path_factory.mktemp("serial") / "drive_long"
    assert main(["process", str(long_bag), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    return out


# --- pure parts ---------------------------------------------------------------------------------

def test_inputs_are_bags_folders_of_bags_and_globs(tmp_path, long_bag):
    fleet = tmp_path / "fleet"
    (fleet / "day1").mkdir(parents=True)
    shutil.copytree(long_bag, fleet / "day1" / "a")
    shutil.copytree(long_bag, fleet / "b")
    shutil.copy(long_bag / "drive_long.mcap", fleet / "c.mcap")
    (fleet / "notes.txt").write_text("not a bag")
    out = fleet / "out"
    shutil.copytree(long_bag, out / "a")   # a previous output inside the input folder is not an input
    found = expand_inputs([str(fleet)], exclude=out)
    assert [p.relative_to(fleet).as_posix() for p in found] == ["b", "c.mcap", "day1/a"]
    assert expand_inputs([str(fleet / "*.mcap"), str(fleet / "b"), str(fleet / "b")]) == [
        fleet / "c.mcap", fleet / "b"]
    assert set(output_names(found).values()) == {"a", "b", "c"}
    shutil.copytree(long_bag, fleet / "day2" / "b")
    with pytest.raises(FleetError, match="would both be written to b/"):
        output_names(expand_inputs([str(fleet)], exclude=out))
    with pytest.raises(FleetError, match="no such bag"):
        expand_inputs([str(tmp_path / "missing")])
    with pytest.raises(FleetError, match="no file or folder matches"):
        expand_inputs([str(tmp_path / "*.db3")])


def test_manifest_skips_a_torn_line_and_appends_after_it(tmp_path):
    manifest = Manifest(tmp_path / "manifest.jsonl")
    entry = ManifestEntry("/bags/a", 10, 5, None, "p", "", 20, 20, "/out/a")
    manifest.append(entry)
    with manifest.path.open("a") as f:
        f.write('{"input": "/bags/b", "size"')   # a driver killed mid-write
    manifest.append(ManifestEntry("/bags/c", 11, 6, "d", "p", "w", 3, 2, "/out/c"))
    entries = manifest.entries()
    assert set(entries) == {"/bags/a", "/bags/c"} and entries["/bags/a"] == entry
    assert all(json.loads(line) for line in manifest.path.read_text().splitlines()[::2])


def test_progress_line_table_and_thread_plan():
    assert progress_line(3, 9, 120, 240, 60.0) == "3/9 inputs, 120 pairs, 2.00 pairs/s, ETA 1:00"
    assert progress_line(0, 9, 0, 240, 5.0).endswith("ETA --")
    rows = [InputReport(SAMPLE, "a", SAMPLE, status="ok", pairs=20, seconds=3.25),
            InputReport(SAMPLE, "broken_bag", SAMPLE, status="failed")]
    table = summary_table(rows)
    assert table[0].split() == ["input", "pairs", "seconds", "status"]
    assert table[1].split() == ["a", "20", "3.2", "ok"] and table[2].split()[-1] == "failed"
    assert table[-1] == "2 inputs: 1 ok, 1 failed"
    assert thread_plan(2, None, 2) == (2, 1, None)
    assert thread_plan(0, None, 8) == (8, 1, None)
    assert thread_plan(1, None, 8) == (1, 8, None)
    jobs, threads, warning = thread_plan(4, 2, 2)
    assert (jobs, threads) == (4, 2) and "8 threads on 2 cores: oversubscribed" in warning


def test_split_windows_cover_the_span_without_gaps():
    windows = split_windows(1000, 1000 + 25 * 10**9, 10.0)
    assert [(w.start_ns, w.end_ns) for w in windows] == [
        (None, 1000 + 10**10), (1000 + 10**10, 1000 + 2 * 10**10), (1000 + 2 * 10**10, None)]
    assert len(split_windows(0, 10**9, 10.0)) == 1


def test_window_gate_warms_up_the_last_frames_before_the_window_in_order():
    warmed = []
    gate = WindowGate(TimeWindow(100, 200), lead=50, warmup_frames=2, warm=warmed.append)
    assert gate.read_from_ns == 50
    assert [gate.route(p, t) for p, t in (("p1", 60), ("p2", 70), ("p3", 80))] == ["warm-up"] * 3
    assert warmed == [] and gate.route("p4", 100) == "process" and warmed == ["p2", "p3"]
    assert not gate.keep(200) and gate.keep(199)
    assert gate.finished(200, deque()) and not gate.finished(200, deque([1]))
    assert not gate.finished(150, deque())
    stateless = WindowGate(TimeWindow(100, None), lead=50, warmup_frames=0, warm=warmed.append)
    assert stateless.route("p", 99) == "skip"


# --- time ranges --------------------------------------------------------------------------------

def test_split_seconds_output_equals_the_serial_run(tmp_path, long_bag, serial_long, capsys):
    out = tmp_path / "split"
    assert main(["process", str(long_bag), "-o", str(out), *SGBM_PARAMS, "--split-seconds", "6",
                 "--quiet"]) == 0
    assert "drive_long  " in capsys.readouterr().out
    assert output_complete(out) and not (tmp_path / ".partial" / "split.ranges").exists()
    assert bag_messages(out) == bag_messages(serial_long)   # bit-identical (sgbm) message by message


class _Memory:
    """A backend whose disparity depends on the last three frames (a stand-in temporal filter)."""

    name = "memory"

    def __init__(self):
        self.seen = deque(maxlen=3)

    def compute(self, left, right):
        self.seen.append(float(left.mean()))
        return np.full(left.shape[:2], 4.0 + np.mean(self.seen) / 64.0, np.float32)


def test_ranges_of_a_stateful_processor_start_warmup_frames_early(tmp_path, long_bag, monkeypatch):
    from ccnext_core.bags.io import BagReader
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.bag.ranges import merge_ranges
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import DepthProcessor, OutputSelection

    config = build_config({"disparity_range": 32})
    outputs = OutputSelection(depth=True, disparity=False, points=False)
    process_bag(long_bag, tmp_path / "serial", config, outputs=outputs, backend=_Memory(), progress=False)
    with BagReader(long_bag) as reader:
        windows = split_windows(reader.start_ns, reader.end_ns, 5.0)

    def split_run(name):
        parts = [tmp_path / name / f"{w.index}" for w in windows]
        for part, window in zip(parts, windows, strict=True):
            process_bag(long_bag, part, config, outputs=outputs, backend=_Memory(), progress=False,
                        window=window)
        merge_ranges(parts, tmp_path / name / "merged")
        return bag_messages(tmp_path / name / "merged")

    serial = bag_messages(tmp_path / "serial")
    assert split_run("cold") != serial          # without warm-up the first frames of each range differ
    monkeypatch.setattr(DepthProcessor, "warmup_frames", 2, raising=False)
    assert split_run("warm") == serial


# --- many inputs, --jobs, a failing bag, resume ---------------------------------------------------

def test_jobs_two_with_a_failing_bag_then_a_rerun_skips_what_is_done(tmp_path, long_bag, serial_long, capsys):
    inputs = tmp_path / "in"
    for name in ("a", "b"):
        shutil.copytree(long_bag, inputs / name)
    broken = inputs / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    out = tmp_path / "out"
    args = ["process", str(inputs), "-o", str(out), *SGBM_PARAMS, "--jobs", "2", "--progress-interval", "0"]
    assert main(args) == 1
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith("error: broken: ")
    assert "progress: 0/3 inputs" in captured.err and "progress: 3/3 inputs" in captured.err
    rows = {line.split()[0]: line.split() for line in captured.out.splitlines()[1:4]}
    assert rows["a"][1:] == ["20", rows["a"][2], "ok"] and rows["broken"][-1] == "failed"
    for name in ("a", "b"):
        assert bag_messages(out / name) == bag_messages(serial_long)
    lines = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert sorted(_name(e["output"]) for e in lines) == ["a", "b"]
    assert all(e["pairs_in"] == e["pairs_out"] == 20 and e["weights_digest"] == "" for e in lines)
    assert not any((out / ".partial").iterdir())

    mtime = (out / "a" / "metadata.yaml").stat().st_mtime_ns
    assert main(args) == 1                       # the broken bag fails again, the others are skipped
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[1:4]}
    assert rows["a"][-1] == rows["b"][-1] == "skipped" and rows["broken"][-1] == "failed"
    assert (out / "a" / "metadata.yaml").stat().st_mtime_ns == mtime
    (out / "b" / "metadata.yaml").unlink()       # an incomplete output is redone
    assert main([*args[:-2], "--param", "min_depth=0.2", "--quiet"]) == 1   # new parameters: redo all
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[1:4]}
    assert rows["a"][-1] == rows["b"][-1] == "ok"


def _name(text):
    return text.rsplit("/", 1)[-1]


def test_ray_without_the_package_is_one_error_line(tmp_path, long_bag, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)   # import ray raises ImportError
    code = main(["process", str(long_bag), str(long_bag), "-o", str(tmp_path / "o"), *SGBM_PARAMS,
                 "--ray"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("error: ") and "ray package" in err[-1] and "ray==" in err[-1]


def _run_until(args, wait_for, timeout_s=300):
    """Start the CLI; return the process once ``wait_for()`` is true (or fail after the timeout)."""
    process = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout_s
    while not wait_for():
        if process.poll() is not None:
            pytest.fail(f"finished before the signal: {process.communicate()}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("nothing happened in time")
        time.sleep(0.05)
    return process


def test_driver_killed_half_way_then_a_rerun_redoes_only_what_was_not_finished(tmp_path, long_bag):
    inputs = tmp_path / "in"
    for name in ("a", "b", "c", "d"):
        shutil.copytree(long_bag, inputs / name)
    out = tmp_path / "out"
    manifest = out / "manifest.jsonl"
    args = ["process", str(inputs), "-o", str(out), *SGBM_PARAMS, "--quiet"]
    process = _run_until(args, lambda: manifest.exists() and manifest.read_text().count("\n") >= 2)
    process.kill()   # SIGKILL: no handler, no cleanup
    process.wait()
    finished = {_name(e["output"]) for e in map(json.loads, manifest.read_text().splitlines())}
    assert 2 <= len(finished) < 4
    for name in finished:
        assert output_complete(out / name)
    for name in {"a", "b", "c", "d"} - finished:   # nothing unfinished looks finished
        assert not output_complete(out / name)
    result = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    status = {line.split()[0]: line.split()[-1] for line in result.stdout.splitlines()[1:5]}
    assert status == {name: "skipped" if name in finished else "ok" for name in "abcd"}
    assert all(output_complete(out / name) for name in "abcd")


def test_sigterm_stops_the_workers_and_exits_143(tmp_path, long_bag):
    inputs = tmp_path / "in"
    for name in ("a", "b", "c", "d", "e"):
        shutil.copytree(long_bag, inputs / name)
    out = tmp_path / "out"
    args = ["process", str(inputs), "-o", str(out), *SGBM_PARAMS, "--jobs", "2", "--progress-interval", "0"]
    process = _run_until(args, lambda: (out / ".partial").is_dir() and any((out / ".partial").iterdir()))
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 143, err
    assert "interrupted by SIGTERM" in err
    manifest = out / "manifest.jsonl"
    lines = manifest.read_text().splitlines() if manifest.exists() else []
    done = {_name(json.loads(line)["output"]) for line in lines}
    for name in "abcde":
        assert output_complete(out / name) == (name in done)
    assert not os.path.exists(out / ".partial") or not any((out / ".partial").iterdir())


def test_messages_from_a_start_time_skip_what_was_logged_before(long_bag):
    from ccnext_core.bags.io import BagReader

    with BagReader(long_bag) as reader:
        every = [(m.topic, m.log_time_ns) for m in reader.messages()]
        start = every[len(every) // 2][1]
        later = [(m.topic, m.log_time_ns) for m in reader.messages(start_ns=start)]
    assert later == [m for m in every if m[1] >= start] and 0 < len(later) < len(every)


def _workers(pid):
    """pids of the spawn workers of process ``pid`` (not multiprocessing's resource tracker)."""
    found = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        cmdline = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ")
        if b"spawn_main" in cmdline:
            found.append(int(child))
    return found


def test_a_killed_worker_fails_only_its_bag_and_the_rerun_redoes_it(tmp_path, long_bag):
    inputs = tmp_path / "in"
    for name in ("a", "b", "c"):
        shutil.copytree(long_bag, inputs / name)
    out = tmp_path / "out"
    args = ["process", str(inputs), "-o", str(out), *SGBM_PARAMS, "--jobs", "2", "--quiet"]
    partial = out / ".partial"
    process = _run_until(args, lambda: partial.is_dir() and any(partial.iterdir()))
    victim = _workers(process.pid)[0]
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 1, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "worker process died (killed by signal 9)" in errors[0]
    failed = errors[0].split()[1].rstrip(":")
    lines = (out / "manifest.jsonl").read_text().splitlines()
    assert sorted(_name(json.loads(line)["output"]) for line in lines) == sorted({"a", "b", "c"} - {failed})
    assert not output_complete(out / failed)
    result = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    status = {line.split()[0]: line.split()[-1] for line in result.stdout.splitlines()[1:4]}
    assert status == {name: "ok" if name == failed else "skipped" for name in "abc"}


def test_progress_is_one_redrawn_line_on_a_terminal_and_periodic_lines_otherwise(capsys):
    from ccnext_ros.bag.fleet import FleetProgress

    tty = FleetProgress(4, 80, enabled=True, tty=True)
    for done in range(5):
        tty.update(done, 20 * done)
    tty.finish()
    err = capsys.readouterr().err
    assert err.count("\r") == 5 and err.count("\n") == 1 and "4/4 inputs, 80 pairs" in err
    plain = FleetProgress(4, 80, enabled=True, interval_s=3600, tty=False)
    for done in range(5):
        plain.update(done, 20 * done, force=done in (0, 4))
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(",")[0] for line in lines] == ["progress: 0/4 inputs", "progress: 4/4 inputs"]
