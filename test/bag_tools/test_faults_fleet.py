"""Fault catalogue of `ccnext-bag process` over many bags (issue 23, "Nothing lost, nothing hung,
nothing unbounded"): fleet processing, split ranges, resume, Ray under hostile use.

Which issue item each test covers:

- item 6, never touch anything outside the output:
  test_a_symlink_in_the_output_is_refused_and_nothing_outside_is_touched (symlinked OUT_DIR,
  ``.partial``, per-input folder, manifest), test_a_symlink_planted_during_the_run_fails_only_its_input
- item 7, resume checks what it skips:
  test_resume_redoes_an_output_truncated_to_half, test_verify_redoes_an_output_changed_in_place
- item 8, split equals serial with every filter:
  test_split_with_state_carried_from_pair_to_pair_is_refused (also the bounded item's tiny
  temporal_alpha, whose lead-in would be the whole bag), test_a_range_run_refuses_the_temporal_filter
- item 9, Ray errors end: test_an_unreachable_ray_address_ends_within_30_s_with_one_line,
  test_ray_connection_has_a_deadline_and_loopback_stays_loopback,
  test_a_ray_port_out_of_range_is_one_usage_line (issue 26's hostile pass: "Connection refused" before),
  test_a_ray_port_that_is_no_ascii_number_is_one_usage_line,
  test_a_ray_port_of_thousands_of_digits_is_out_of_range (issue 29's hostile pass: an Arabic-Indic
  digit taken as port 3, a superscript 2 or 5000 digits an int() ValueError, ray://HOST:abc sent to ray)
- (bounded) split length: test_split_seconds_out_of_range_is_one_line,
  test_split_seconds_1e_9_is_refused_in_bounded_memory, test_split_windows_refuse_too_many_ranges,
  test_a_lead_in_many_times_the_range_is_refused (a lead-in reading the bag again for every range)
- (bounded) jobs: test_jobs_never_start_more_workers_than_tasks
- (bounded) manifest parsing: test_manifest_lines_are_parsed_within_bounds
- (clear) errors name the file: test_a_manifest_with_invalid_utf8_is_named_and_its_inputs_redone,
  test_a_manifest_that_is_a_fifo_is_named_at_once,
  test_an_unreadable_input_file_is_named_and_fails_only_its_input
- (clear) true advice on a full disk: test_a_full_disk_says_rerun_not_reindex_and_removes_the_partial
- (clear) text from a file is escaped: test_topic_names_from_the_bag_are_escaped_when_printed
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fleet_bags import SGBM_PARAMS, bag_messages, write_long_bag

from ccnext_ros.bag.fleet import FleetError, Manifest, ManifestEntry, ProcessPool
from ccnext_ros.bag.ray_runner import check_address

pytest.importorskip("rclpy")

from ccnext_ros.bag.cli import main  # noqa: E402

CLI = [sys.executable, "-m", "ccnext_ros.bag.cli"]


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    return write_long_bag(tmp_path_factory.mktemp("long") / "drive_long")


@pytest.fixture
def two_bags(tmp_path, long_bag):
    """A folder of two bags, ``a`` and ``b``."""
    inputs = tmp_path / "in"
    for name in ("a", "b"):
        shutil.copytree(long_bag, inputs / name)
        (inputs / name / "drive_long.mcap").rename(inputs / name / f"{name}.mcap")
        meta = inputs / name / "metadata.yaml"
        meta.write_text(meta.read_text().replace("drive_long.mcap", f"{name}.mcap"))
    return inputs


def _errors(text):
    return [line for line in text.splitlines() if line.startswith("error:")]


def _status(stdout):
    rows = [line.split() for line in stdout.splitlines()]
    return {row[0]: row[-1] for row in rows if len(row) == 4 and row[0] in ("a", "b")}


# --- item 6: nothing outside the output ------------------------------------------------------------

@pytest.mark.parametrize("link", ["OUT", ".partial", "a", "manifest.jsonl"])
def test_a_symlink_in_the_output_is_refused_and_nothing_outside_is_touched(tmp_path, two_bags, capsys, link):
    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "a").mkdir(parents=True)
    (elsewhere / "a" / "keep.txt").write_text("not yours")
    (elsewhere / "manifest.jsonl").write_text("")
    out = tmp_path / "out"
    if link == "OUT":
        out.symlink_to(elsewhere, target_is_directory=True)
        named = out
    else:
        out.mkdir()
        target = {".partial": elsewhere, "a": elsewhere / "a", "manifest.jsonl": elsewhere / "manifest.jsonl"}
        (out / link).symlink_to(target[link])
        named = out / link
    code = main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(_errors(err)) == 1 and f"{named} is a symbolic link" in _errors(err)[0]
    assert (elsewhere / "a" / "keep.txt").read_text() == "not yours"
    assert sorted(p.name for p in elsewhere.iterdir()) == ["a", "manifest.jsonl"]
    assert (elsewhere / "manifest.jsonl").read_text() == ""


def test_one_bag_below_a_symlinked_parent_folder_is_fine(tmp_path, long_bag, capsys):
    """-o OUT of one bag owns OUT and the .partial beside it, not the user's folder above them."""
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real", target_is_directory=True)
    out = tmp_path / "link" / "out"
    assert main(["process", str(long_bag), "-o", str(out), *SGBM_PARAMS, "--jobs", "2", "--quiet"]) == 0
    assert (tmp_path / "real" / "out" / "metadata.yaml").is_file()
    (tmp_path / "real" / ".partial").rmdir()
    (tmp_path / "real" / ".partial").symlink_to(tmp_path, target_is_directory=True)
    assert main(["process", str(long_bag), "-o", str(tmp_path / "link" / "out2"), *SGBM_PARAMS, "--jobs",
                 "2", "--quiet"]) == 2
    assert "link/.partial is a symbolic link" in capsys.readouterr().err


def test_a_symlink_planted_during_the_run_fails_only_its_input(tmp_path, two_bags, capsys, monkeypatch):
    """A link that appears after the start (between the check and the rename) is refused too."""
    from ccnext_ros.bag import fleet

    elsewhere = tmp_path / "elsewhere"
    (elsewhere / "keep").mkdir(parents=True)
    out = tmp_path / "out"
    real_run_task = fleet.run_task

    def run_then_plant(settings, task, stop=None):
        result = real_run_task(settings, task, stop)
        if task.name == "a":
            (out / "a").symlink_to(elsewhere / "keep", target_is_directory=True)
        return result

    monkeypatch.setattr(fleet, "run_task", run_then_plant)
    code = main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"])
    captured = capsys.readouterr()
    assert code == 1
    assert _status(captured.out) == {"a": "failed", "b": "ok"}
    errors = _errors(captured.err)
    assert len(errors) == 1 and f"{out / 'a'} is a symbolic link" in errors[0]
    assert (elsewhere / "keep").is_dir() and not (out / ".partial" / "a").exists()


# --- item 7: resume checks what it skips ------------------------------------------------------------

def test_resume_redoes_an_output_truncated_to_half(tmp_path, two_bags, capsys):
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    reference = bag_messages(out / "a")
    capsys.readouterr()
    mcap = out / "a" / "a.mcap"
    with mcap.open("r+b") as f:
        f.truncate(mcap.stat().st_size // 2)
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    assert _status(capsys.readouterr().out) == {"a": "ok", "b": "skipped"}
    assert bag_messages(out / "a") == reference
    entries = Manifest(out / "manifest.jsonl").entries()
    assert set(getattr(entries[str((two_bags / "a").resolve())], "files", None) or ()) == {
        "a.mcap", "metadata.yaml"}


def test_verify_redoes_an_output_changed_in_place(tmp_path, two_bags, capsys):
    from ccnext_ros.bag.fleet import output_intact

    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    capsys.readouterr()
    mcap = out / "b" / "b.mcap"
    data = bytearray(mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF          # same size: only the digest tells
    mcap.write_bytes(bytes(data))
    entry = Manifest(out / "manifest.jsonl").entries()[str((two_bags / "b").resolve())]
    assert output_intact(out / "b", entry.files) and not output_intact(out / "b", entry.files, verify=True)
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet", "--verify"]) == 0
    # --verify also resumes by the inputs' digest, which the first run did not record: both redone
    assert _status(capsys.readouterr().out) == {"a": "ok", "b": "ok"}
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet", "--verify"]) == 0
    assert _status(capsys.readouterr().out) == {"a": "skipped", "b": "skipped"}
    assert output_intact(out / "b", Manifest(out / "manifest.jsonl").entries()[
        str((two_bags / "b").resolve())].files, verify=True)


# --- item 8: split equals serial, or is refused -------------------------------------------------------

@pytest.mark.parametrize("params", [["--param", "temporal_alpha=0.4"], ["--param", "temporal_alpha=0.001"],
                                    ["--param", "temporal_hold_frames=2"],
                                    ["--param", "points_period_s=0.5", "--outputs", "depth,points"]])
def test_split_with_state_carried_from_pair_to_pair_is_refused(tmp_path, long_bag, capsys, params):
    out = tmp_path / "split"
    code = main(["process", str(long_bag), "-o", str(out), *SGBM_PARAMS, *params, "--split-seconds", "5",
                 "--jobs", "2", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(_errors(err)) == 1, err
    assert "--split-seconds would not equal the serial run" in err
    assert not out.exists() and not (tmp_path / ".partial").exists()


def test_a_range_run_refuses_the_temporal_filter(tmp_path, long_bag):
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.bag.ranges import SplitError, TimeWindow
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import OutputSelection

    config = build_config({"disparity_range": 32, "temporal_alpha": 0.4})
    with pytest.raises(SplitError, match="temporal filter"):
        process_bag(long_bag, tmp_path / "range", config, outputs=OutputSelection(True, False, False),
                    progress=False, window=TimeWindow(None, 10**18))
    assert not (tmp_path / "range").exists()


# --- item 9: Ray errors end ---------------------------------------------------------------------------

def test_an_unreachable_ray_address_ends_within_30_s_with_one_line(tmp_path, long_bag):
    pytest.importorskip("ray", reason="ray is not installed (scripts/setup.sh installs it)")
    start = time.monotonic()
    proc = subprocess.Popen([*CLI, "process", str(long_bag), "-o", str(tmp_path / "out"), *SGBM_PARAMS,
                             "--backend", "sgbm", "--quiet", "--ray", "127.0.0.1:1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("--ray 127.0.0.1:1 still running after 120 s")
    seconds = time.monotonic() - start
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert proc.returncode == 1, stderr
    assert len(lines) == 1 and lines[0].startswith("error: cannot reach Ray at 127.0.0.1:1: "), stderr
    assert seconds < 30, seconds
    assert not (tmp_path / "out" / "manifest.jsonl").exists()


def test_ray_connection_has_a_deadline_and_loopback_stays_loopback():
    import threading

    from ccnext_ros.bag.ray_runner import RayStartError, address_host_port, init_within, is_loopback

    release = threading.Event()

    class Stuck:   # a ray whose init never returns (a port that is open but no Ray server)
        @staticmethod
        def init(**options):
            release.wait(60)

    start = time.monotonic()
    with pytest.raises(RayStartError, match="no Ray answer within"):
        init_within(Stuck, 0.5, "reach Ray at 127.0.0.1:6379", address="127.0.0.1:6379")
    assert time.monotonic() - start < 5
    release.set()
    assert address_host_port("ray://10.0.0.2:10001") == ("10.0.0.2", 10001)
    assert address_host_port("127.0.0.1:1") == ("127.0.0.1", 1) and address_host_port("auto") is None
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("10.0.0.2") and not is_loopback("example.org")


@pytest.mark.parametrize("address", ["127.0.0.1:99999", "ray://10.0.0.2:0", "HOST:65536"])
def test_a_ray_port_out_of_range_is_one_usage_line(tmp_path, long_bag, capsys, address):
    """Hostile pass of issue 26: --ray=HOST:99999 probed and failed with "Connection refused", which
    sends the user looking for a server instead of at the typo."""
    code = main(["process", str(long_bag), "-o", str(tmp_path / "out"), *SGBM_PARAMS, "--backend", "sgbm",
                 "--quiet", f"--ray={address}"])
    errors = _errors(capsys.readouterr().err)
    said = f"error: --ray {address}: port {address.rsplit(':', 1)[1]} is not a TCP port (1-65535)"
    assert code == 2 and errors == [said], errors
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address", ["127.0.0.1:\u0663", "127.0.0.1:\uff16\uff13\uff17\uff19",
                                     "127.0.0.1:\u00b2", "ray://10.0.0.2:abc", "ray://:6379"])
def test_a_ray_port_that_is_no_ascii_number_is_one_usage_line(tmp_path, long_bag, capsys, address):
    """Hostile pass of issue 29: str.isdigit is true for '\u0663' (Arabic-Indic 3) and full-width digits,
    so 127.0.0.1:\u0663 was taken as port 3 and handed to ray; '\u00b2' was a ValueError line naming int();
    ray://HOST:abc and ray://:6379 went to ray.init."""
    code = main(["process", str(long_bag), "-o", str(tmp_path / "out"), *SGBM_PARAMS, "--backend", "sgbm",
                 "--quiet", f"--ray={address}"])
    errors = _errors(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "not a Ray address" in errors[0], errors
    assert not (tmp_path / "out").exists()


def test_a_ray_port_of_thousands_of_digits_is_out_of_range():
    """Hostile pass of issue 29: a 5000-digit port passed int()'s digit limit (a ValueError line)."""
    with pytest.raises(FleetError, match=r"is not a TCP port \(1-65535\)"):
        check_address("127.0.0.1:" + "9" * 5000)
    check_address("ray://[::1]")   # the client's default port; IPv6 brackets are no port


# --- bounded: --split-seconds, --jobs, the manifest ------------------------------------------------------

@pytest.mark.parametrize("seconds", ["inf", "nan", "1e-10", "0.5"])
def test_split_seconds_out_of_range_is_one_line(tmp_path, long_bag, capsys, seconds):
    code = main(["process", str(long_bag), "-o", str(tmp_path / "out"), *SGBM_PARAMS, "--split-seconds",
                 seconds, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(_errors(err)) == 1 and "--split-seconds must be a finite number" in err, err


def test_split_seconds_1e_9_is_refused_in_bounded_memory(tmp_path, long_bag):
    """Found: 1e-9 grew to 23 GB. Run under a 4 GiB address-space limit, so the old behaviour ends
    in MemoryError (exit 1) instead of taking the machine."""
    # A small Python starts the tool and reads its peak: ru_maxrss of a child forked by pytest itself
    # would start at pytest's own RSS (kept across exec), which a long suite makes large.
    wrapper = ("import resource, subprocess, sys\n"
               "resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))\n"
               "code = subprocess.run(sys.argv[1:]).returncode\n"
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, code)\n")
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", wrapper, *CLI, "process", str(long_bag), "-o",
                             str(tmp_path / "out"), *SGBM_PARAMS, "--backend", "sgbm", "--split-seconds",
                             "1e-9", "--jobs", "2", "--quiet"], capture_output=True, text=True, timeout=300)
    seconds = time.monotonic() - start
    peak_kb, code = (int(v) for v in result.stdout.split()[-2:])
    assert code == 2, result.stderr
    assert _errors(result.stderr) == [line for line in result.stderr.splitlines() if line.strip()]
    assert "--split-seconds must be a finite number" in result.stderr
    peak_mb = peak_kb / 1024
    assert peak_mb < 1500 and seconds < 120, (peak_mb, seconds)


def test_split_windows_refuse_too_many_ranges():
    from ccnext_ros.bag.ranges import MAX_RANGES, SplitError, split_windows

    assert len(split_windows(0, MAX_RANGES * 10**9 - 1, 1.0)) == MAX_RANGES
    with pytest.raises(SplitError, match=f"more than {MAX_RANGES}"):
        split_windows(0, 100 * MAX_RANGES * 10**9, 1.0)


def test_a_lead_in_many_times_the_range_is_refused(tmp_path, long_bag, capsys):
    """20 frames at 1 Hz, queue_size 40: each 1-s range would read 43 s before it (the whole bag
    again for every range)."""
    code = main(["process", str(long_bag), "-o", str(tmp_path / "out"), *SGBM_PARAMS, "--param",
                 "queue_size=40", "--split-seconds", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and len(_errors(err)) == 1, err
    assert "each range would read 43 s before it" in err and "give --split-seconds 11 or more" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / ".partial").exists()


def test_jobs_never_start_more_workers_than_tasks(tmp_path, two_bags, long_bag, capsys, monkeypatch):
    started = []
    real_start = ProcessPool._start

    def counted(self):
        started.append(1)
        if len(started) > 3:   # fail before the old code spawns 64 workers (4.5 GB)
            raise AssertionError(f"{len(started)} workers started")
        return real_start(self)

    monkeypatch.setattr(ProcessPool, "_start", counted)
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--jobs", "64", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert len(started) <= 2 and "note: --jobs 64: 2 inputs, so 2 worker processes" in err, err
    started.clear()
    assert main(["process", str(long_bag), "-o", str(tmp_path / "split"), *SGBM_PARAMS, "--jobs", "64",
                 "--split-seconds", "8", "--quiet"]) == 0   # 20 s: 3 ranges
    err = capsys.readouterr().err
    assert len(started) <= 3 and "3 tasks to run, so at most 3 worker processes" in err, err


def test_manifest_lines_are_parsed_within_bounds(tmp_path):
    from ccnext_ros.bag.fleet import MANIFEST_MAX_LINE

    good = ManifestEntry("/bags/a", 10, 5, None, "p", "", 20, 20, "/out/a")
    manifest = Manifest(tmp_path / "manifest.jsonl")
    manifest.append(good)
    with manifest.path.open("a") as f:
        f.write("[" * 30_000 + "]" * 30_000 + "\n")        # 3 x 10^4 deep, shorter than the line limit
        f.write('{"input": "' + "x" * (MANIFEST_MAX_LINE + 10) + '"}\n')          # too long
        f.write(json.dumps({**json.loads(json.dumps(good.__dict__)), "input": ["not", "a", "path"]}) + "\n")
        f.write('{"input": {"a": {"b": {"c": {"d": 1}}}}}\n')                     # too deep
        f.write('"just a string"\n')
    entries = manifest.entries()
    assert entries == {"/bags/a": good}
    where = [p.split(": ", 1)[0] for p in manifest.problems]
    assert where == [f"{manifest.path} line {n}" for n in range(2, 7)]
    assert all(len(p) < 300 for p in manifest.problems), manifest.problems   # never the value itself
    assert "nested deeper than" in manifest.problems[0] and "longer than" in manifest.problems[1]
    assert "input is a JSON list" in manifest.problems[2]


def test_a_manifest_with_invalid_utf8_is_named_and_its_inputs_redone(tmp_path, two_bags, capsys):
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    capsys.readouterr()
    manifest = out / "manifest.jsonl"
    lines = manifest.read_bytes().splitlines(keepends=True)
    manifest.write_bytes(lines[0][:20] + b"\xff\xfe" + lines[0][20:] + lines[1])
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    captured = capsys.readouterr()
    warned = [line for line in captured.err.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and f"{manifest} line 1: not valid UTF-8" in warned[0], captured.err
    assert sorted(_status(captured.out).values()) == ["ok", "skipped"]


def test_a_manifest_that_is_a_fifo_is_named_at_once(tmp_path):
    import threading

    from ccnext_ros.bag.fleet import FleetError

    os.mkfifo(tmp_path / "manifest.jsonl")
    outcome = {}

    def read():
        try:
            Manifest(tmp_path / "manifest.jsonl").entries()
        except FleetError as err:
            outcome["error"] = str(err)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(20)
    if reader.is_alive():   # the old code blocks in open() until a writer comes: let it go
        with open(tmp_path / "manifest.jsonl", "wb"):
            pass
        pytest.fail("reading a FIFO manifest blocked")
    assert outcome["error"] == f"manifest {tmp_path / 'manifest.jsonl'} is a FIFO, not a regular file"


def test_an_unreadable_input_file_is_named_and_fails_only_its_input(tmp_path, two_bags, capsys, monkeypatch):
    from ccnext_ros.bag import fleet

    real_identity = fleet.input_identity

    def vanished(path, verify=False):
        if path.name == "a":
            raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(path / "a.mcap"))
        return real_identity(path, verify)

    monkeypatch.setattr(fleet, "input_identity", vanished)
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 1
    captured = capsys.readouterr()
    assert _status(captured.out) == {"a": "failed", "b": "ok"}
    assert _errors(captured.err) == [f"error: a: {two_bags / 'a' / 'a.mcap'}: No such file or directory"]


# --- clear errors: full disk, escaped text --------------------------------------------------------------

def test_a_full_disk_says_rerun_not_reindex_and_removes_the_partial(tmp_path, two_bags, capsys, monkeypatch):
    from ccnext_core.bags import mcap_writer

    real_write = mcap_writer.McapWriter.write_message

    def full_for_a(self, *args, **kwargs):
        if self.path.parent.name == "a" and self.path.parent.parent.name == ".partial":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(self, *args, **kwargs)

    monkeypatch.setattr(mcap_writer.McapWriter, "write_message", full_for_a)
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 1
    captured = capsys.readouterr()
    errors = _errors(captured.err)
    assert len(errors) == 1 and errors[0].startswith(f"error: a: {out / '.partial' / 'a'}: "), errors
    assert "No space left on device" in errors[0] and "reindex" not in errors[0]
    assert "free space and run the same command again" in errors[0]
    assert _status(captured.out) == {"a": "failed", "b": "ok"}
    assert not (out / ".partial" / "a").exists() and not (out / "a").exists()
    monkeypatch.setattr(mcap_writer.McapWriter, "write_message", real_write)
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    assert _status(capsys.readouterr().out) == {"a": "ok", "b": "skipped"}


def _escape_bag(path: Path) -> Path:
    """A stereo bag whose namespace holds a terminal escape sequence."""
    from small_bags import frame_messages

    from ccnext_core.bags.io import BagWriter
    from ccnext_core.scenes.sample import SceneConfig

    config = SceneConfig(width=64, height=32, fx=40.0, fy=40.0, cx=31.5, cy=15.5)
    with BagWriter(path) as bag:
        for topic, log_time, data, msgtype in frame_messages(4, config):
            bag.write(topic.replace("/stereo/", "/st\x1b]0;owned\x07/"), log_time, data, msgtype)
    return path


def test_topic_names_from_the_bag_are_escaped_when_printed(tmp_path, capsys):
    bag = _escape_bag(tmp_path / "evil")
    code = main(["process", str(bag), "-o", str(tmp_path / "out"), "--param", "disparity_range=16",
                 "--param", "correlation_window_size=5", "--outputs", "depth", "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    output = [line for line in captured.out.splitlines() if line.startswith("output:")]
    assert output and "\x1b" not in captured.out + captured.err and "\\x1b]0;owned\\x07" in output[0]
    # a fleet run's warnings and errors about such a bag are escaped too
    code = main(["process", str(bag), "-o", str(tmp_path / "fleet"), "--param", "disparity_range=16",
                 "--left-image", "/nope/left", "--right-image", "/nope/right", "--left-info", "/nope/li",
                 "--right-info", "/nope/ri", "--jobs", "2", "--quiet"])
    captured = capsys.readouterr()
    assert code == 1 and "\x1b" not in captured.out + captured.err, captured.err
