"""Hostile pass over issue 23's bag tools ("Nothing lost, nothing hung, nothing unbounded"): what still
broke after the first fault catalogues (test_faults_fleet.py, test_faults_bag_cli.py,
test/bags/test_faults_bags.py). Each test failed on the code before its fix.

`ccnext-bag process IN... -o OUT_DIR`:
- test_an_input_named_like_the_runs_own_folder_or_manifest_is_refused: an input named ``.partial``
  had its output renamed over OUT_DIR/.partial (removing the other inputs' unfinished outputs, then
  "No such file ...: free space and run again"); one named ``manifest.jsonl`` took the manifest's
  place, so no input could ever be listed. Now one ``error:`` line, exit 2, nothing written.
- test_symlink_loops_in_an_input_folder_are_searched_once: two ``up -> ..`` links below an input
  folder made the search follow them 40 levels deep, 2^40 folders (a run still scanning after 10
  minutes at 550 MB, deaf to its first SIGTERM).
- test_a_globstar_pattern_finds_bags_at_any_depth_without_following_loops: a quoted
  ``'day2/**/*.db3'`` (BAG_TOOLS.md's example) matched only ``day2/*/*.db3``.
- test_a_globstar_pattern_skips_hidden_folders_and_the_output_like_a_shell: pathlib's ``**`` also
  entered hidden folders (a run's ``.partial/``) and the output folder inside the searched tree.
- test_a_stop_while_planning_ends_the_planning: SIGINT/SIGTERM while the inputs are planned
  (identities, sha256 with --verify, each bag opened) was only seen once every input was planned.
- test_an_edited_manifest_cannot_skip_a_truncated_output: a manifest line whose ``files`` left out
  the storage file let a truncated output be skipped as complete.
- test_an_output_inside_an_input_bag_is_refused: ``-o`` inside (or equal to) an input bag folder
  wrote the outputs, ``.partial`` and the manifest into the user's bag.
- test_a_manifest_of_many_bad_lines_is_read_in_bounded_memory: one kept message per ignored line
  (and a list of every line): 10 MB of bad lines took 1 GB of memory.
- test_a_second_run_on_one_output_folder_is_refused: two runs on one OUT_DIR removed each other's
  ``.partial`` outputs (an input lost, false "free space" advice); the second now stops at once.

- test_threads_per_job_over_the_limit_is_one_usage_error: --threads-per-job 100000 failed each
  input (exit 1) after the workers started, instead of one usage error.

- test_an_output_namespace_ros_refuses_is_one_usage_error: --output-ns with a space, a control
  character, no leading slash or 3000 characters wrote a bag no player accepts.

Storage tools:
- test_reindex_refuses_a_file_that_grows_while_it_is_reindexed: a bag still being recorded was
  replaced by the copy of what was there at the scan; what the recorder wrote after went to the
  unlinked file (1.6 MB lost by hand). Now refused, the file left as it is.
- test_reindex_in_a_read_only_folder_says_the_original_is_kept: EROFS from removing the absent
  copy replaced the error line by a raw ``[Errno 30] ...`` without saying the original is kept.
- test_a_metadata_yaml_naming_one_file_many_times_reads_it_once: every tool read the file once
  per listing (counts x5000, 5000 descriptors; 16 MB of metadata.yaml could list it 1.3 M times).
- test_convert_pairs_refuses_an_image_over_the_pixel_limit_without_decoding: a 1.1 MB png of
  20000x20000 zeros took 8.3 GB and 52 s (OpenCV allocates what the header says).
- test_play_durations_out_of_range_are_one_error_line_before_ros_starts: --start-offset 1e300 was
  an OverflowError traceback, nan a line naming no option, -5 played anyway (after 5 s); --delay nan
  named no option, --delay inf waited for ever.
- test_convert_pairs_rate_whose_stamps_do_not_fit_is_one_error_line: --rate 1e-20 was a
  struct.error traceback; inf / 1e300 stamped every pair alike.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import pytest
import yaml
from fleet_bags import SGBM_PARAMS, write_long_bag
from small_bags import read_all, write_mcap_bag

from ccnext_core.bags import reindex as reindex_module
from ccnext_core.errors import BagError

pytest.importorskip("rclpy")

from ccnext_ros.bag import fleet  # noqa: E402
from ccnext_ros.bag.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def long_bag(tmp_path_factory):
    return write_long_bag(tmp_path_factory.mktemp("long") / "drive_long")


def _copy_bag(src: Path, dest: Path) -> Path:
    """A copy of the bag ``src`` whose storage file is named after ``dest``."""
    shutil.copytree(src, dest)
    (dest / f"{src.name}.mcap").rename(dest / f"{dest.name}.mcap")
    meta = dest / "metadata.yaml"
    meta.write_text(meta.read_text().replace(f"{src.name}.mcap", f"{dest.name}.mcap"))
    return dest


@pytest.fixture
def two_bags(tmp_path, long_bag):
    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in ("a", "b"):
        _copy_bag(long_bag, inputs / name)
    return inputs


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def _status(stdout: str) -> dict[str, str]:
    rows = [line.split() for line in stdout.splitlines()]
    return {row[0]: row[-1] for row in rows if len(row) == 4 and row[1].isdigit()}


# --- process: the run's own names, folder loops, stops, manifest, concurrency ---------------------------

@pytest.mark.parametrize("name", [".partial", "manifest.jsonl"])
def test_an_input_named_like_the_runs_own_folder_or_manifest_is_refused(tmp_path, long_bag, two_bags, capsys,
                                                                         name):
    odd = _copy_bag(long_bag, tmp_path / "odd" / name)
    out = tmp_path / "out"
    code = main(["process", str(odd), str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"])
    errors = _errors(capsys.readouterr().err)
    assert code == 2
    assert len(errors) == 1 and f"{odd}: its output folder would be OUT_DIR/{name}" in errors[0], errors
    assert not out.exists()


def test_symlink_loops_in_an_input_folder_are_searched_once(tmp_path, long_bag, monkeypatch):
    folder = tmp_path / "fleet"
    _copy_bag(long_bag, folder / "sub" / "bag1")
    for link in ("up1", "up2"):
        (folder / "sub" / link).symlink_to("..", target_is_directory=True)
    (folder / "self").symlink_to(".", target_is_directory=True)
    real_is_bag, calls = fleet.is_bag, []

    def counted(path):
        calls.append(path)
        if len(calls) > 1000:   # the loop: 2^40 folders before the kernel's 40 links stop it
            raise RuntimeError("the search follows a symbolic link loop")
        return real_is_bag(path)

    monkeypatch.setattr(fleet, "is_bag", counted)
    found = fleet.expand_inputs([str(folder)])
    assert [p.resolve() for p in found] == [(folder / "sub" / "bag1").resolve()]
    assert len(calls) < 20


def test_a_globstar_pattern_finds_bags_at_any_depth_without_following_loops(tmp_path, long_bag):
    """BAG_TOOLS.md's ``'day2/**/*.db3'``: glob.glob without recursive read ``**`` as ``*``."""
    day = tmp_path / "day2"
    (day / "x" / "y").mkdir(parents=True)
    for bag in (day / "top.mcap", day / "x" / "y" / "deep.mcap"):
        shutil.copyfile(long_bag / "drive_long.mcap", bag)
    (day / "x" / "up").symlink_to("..", target_is_directory=True)
    (day / "x" / "up2").symlink_to("..", target_is_directory=True)
    assert fleet.expand_inputs([f"{day}/**/*.mcap"]) == [day / "top.mcap", day / "x" / "y" / "deep.mcap"]


def test_a_globstar_pattern_skips_hidden_folders_and_the_output_like_a_shell(tmp_path, long_bag, monkeypatch):
    """Relative ``'day2/**/*.mcap'`` from the working folder, zero folders deep too; hidden folders
    (a run's ``.partial/``) and the output folder inside the tree are left out, as bash's globstar
    (dotglob off) and a folder input leave them out (issue 26: pathlib's ``**`` entered them)."""
    day = tmp_path / "day2"
    for bag in (day / "top.mcap", day / "x" / "y" / "deep.mcap", day / ".hidden" / "h.mcap",
                day / "depth" / "top" / "top.mcap", day / "depth" / ".partial" / "p" / "p.mcap"):
        bag.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(long_bag / "drive_long.mcap", bag)
    monkeypatch.chdir(tmp_path)
    found = fleet.expand_inputs(["day2/**/*.mcap"], exclude="day2/depth")
    assert found == [Path("day2/top.mcap"), Path("day2/x/y/deep.mcap")]
    assert fleet.expand_inputs(["day2/.hidden/*.mcap"]) == [Path("day2/.hidden/h.mcap")]   # spelled out


def test_a_stop_while_planning_ends_the_planning(tmp_path, two_bags, capsys, monkeypatch):
    """The first signal comes while the first input is planned: the second is not planned at all."""
    import signal

    real_identity, planned = fleet.input_identity, []

    def signalled(path, verify=False):
        planned.append(path.name)
        identity = real_identity(path, verify)
        os.kill(os.getpid(), signal.SIGTERM)   # main's StopRequest handles it (sets the flag)
        return identity

    monkeypatch.setattr(fleet, "input_identity", signalled)
    out = tmp_path / "out"
    code = main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet", "--verify"])
    captured = capsys.readouterr()
    assert code == 143
    assert planned == ["a"]
    assert _status(captured.out) == {"a": "interrupted", "b": "interrupted"}
    assert not (out / "a").exists() and not (out / "b").exists()


def test_an_edited_manifest_cannot_skip_a_truncated_output(tmp_path, two_bags, capsys):
    out = tmp_path / "out"
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    capsys.readouterr()
    manifest = out / "manifest.jsonl"
    entries = [json.loads(line) for line in manifest.read_text().splitlines()]
    for entry in entries:   # a's storage file left out of its record: only metadata.yaml is checked
        if entry["input"].endswith("/a"):
            entry["files"] = {k: v for k, v in entry["files"].items() if k == "metadata.yaml"}
    manifest.write_text("".join(json.dumps(e) + "\n" for e in entries))
    mcap = out / "a" / "a.mcap"
    with mcap.open("r+b") as f:
        f.truncate(1000)
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0
    assert _status(capsys.readouterr().out) == {"a": "ok", "b": "skipped"}
    assert mcap.stat().st_size > 1000
    assert not read_all(out / "a")[1]   # no damage: the output was written again


@pytest.mark.parametrize("case", ["one bag", "one bag --jobs 2", "fleet"])
def test_an_output_inside_an_input_bag_is_refused(tmp_path, two_bags, capsys, case):
    """It was written into the user's bag folder (OUT_DIR = an input: .partial, manifest and outputs
    among its files, and that input, changed by its own output, never skipped again)."""
    bag = two_bags / "a"
    before = sorted(p.name for p in bag.iterdir())
    if case == "fleet":
        args, out = [str(bag), str(two_bags / "b"), "-o", str(bag)], bag
    else:
        args, out = [str(bag), "-o", str(bag / "depth")], bag / "depth"
        args += ["--jobs", "2"] if case.endswith("--jobs 2") else []
    assert main(["process", *args, *SGBM_PARAMS, "--quiet"]) == 2
    errors = _errors(capsys.readouterr().err)
    assert errors == [f"error: {out}: inside the input bag {bag}; write the output elsewhere"]
    assert sorted(p.name for p in bag.iterdir()) == before


def test_a_manifest_of_many_bad_lines_is_read_in_bounded_memory(tmp_path):
    """Every ignored line kept its message (and the file was split into a list of lines): 10 MB of
    ``x`` lines took 1 GB (108 MB now), the 256 MiB allowed would have taken some 26 GB."""
    import tracemalloc

    path = tmp_path / "manifest.jsonl"
    path.write_bytes(b"x\n" * 200_000)
    manifest = fleet.Manifest(path)
    tracemalloc.start()
    try:
        assert manifest.entries() == {}
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(manifest.problems) == 5 and manifest.ignored == 200_000
    assert peak < 8 << 20, peak   # the file's 400 kB a few times, not a message per line
    notes = fleet._manifest_notes(manifest.problems, manifest.ignored)
    assert len(notes) == 6 and notes[-1] == "warning: 199995 more manifest lines ignored"


def test_a_second_run_on_one_output_folder_is_refused(tmp_path, two_bags, capsys):
    """A run holds OUT_DIR (flock on the folder); one started meanwhile stops at once, touching
    nothing of the first's (its .partial outputs stay)."""
    out = tmp_path / "out"
    (out / ".partial" / "a").mkdir(parents=True)
    (out / ".partial" / "a" / "a.mcap").write_bytes(b"the first run's unfinished output")
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)   # as the first run holds it
        code = main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"])
        errors = _errors(capsys.readouterr().err)
        assert code == 2
        assert len(errors) == 1 and f"{out}: another `ccnext-bag process` is writing" in errors[0], errors
        assert (out / ".partial" / "a" / "a.mcap").read_bytes() == b"the first run's unfinished output"
        assert sorted(p.name for p in out.iterdir()) == [".partial"]
    finally:
        os.close(fd)
    assert main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--quiet"]) == 0   # let go: runs
    assert _status(capsys.readouterr().out) == {"a": "ok", "b": "ok"}


def test_threads_per_job_over_the_limit_is_one_usage_error(tmp_path, two_bags, capsys):
    """It failed every input, one error line each (exit 1), after starting the workers."""
    out = tmp_path / "out"
    code = main(["process", str(two_bags), "-o", str(out), *SGBM_PARAMS, "--jobs", "2", "--threads-per-job",
                 "100000", "--quiet"])
    errors = _errors(capsys.readouterr().err)
    assert code == 2
    assert errors == ["error: --threads-per-job must be 0 to 256, got 100000"]
    assert not out.exists()


@pytest.mark.parametrize("ns", ["/a b", "relative", "/st\x1b[31m", "/" + "a" * 3000])
def test_an_output_namespace_ros_refuses_is_one_usage_error(tmp_path, long_bag, capsys, ns):
    """Such a bag was written (exit 0) and then refused by `ccnext-bag play` and `ros2 bag play`."""
    out = tmp_path / "out"
    code = main(["process", str(long_bag), "-o", str(out), *SGBM_PARAMS, "--output-ns", ns, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(_errors(err)) == 1 and _errors(err)[0].startswith("error: --output-ns "), err
    assert "\x1b" not in err and len(_errors(err)[0]) < 400   # escaped, bounded
    assert not out.exists()


# --- storage tools ----------------------------------------------------------------------------------------

def _died(tmp_path: Path) -> tuple[Path, Path]:
    bag = write_mcap_bag(tmp_path / "died", frames=6)
    (bag / "metadata.yaml").unlink()
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-200])        # summary and footer gone: a killed recorder
    return bag, mcap


def test_reindex_refuses_a_file_that_grows_while_it_is_reindexed(tmp_path, monkeypatch):
    bag, mcap = _died(tmp_path)
    real_check = reindex_module._check_holds

    def recorder_appends(file, tmp, held):
        real_check(file, tmp, held)
        with file.open("ab") as f:   # the recorder, still alive, writes its next chunk
            f.write(b"\x06" * 4096)

    monkeypatch.setattr(reindex_module, "_check_holds", recorder_appends)
    before = mcap.read_bytes()
    with pytest.raises(BagError, match="changed while it was reindexed") as err:
        reindex_module.reindex_bag(bag)
    assert str(mcap) in str(err.value) and "left unchanged" in str(err.value)
    assert mcap.read_bytes() == before + b"\x06" * 4096   # nothing the recorder wrote is lost
    assert not (bag / (mcap.name + reindex_module.TMP_SUFFIX)).exists()


def test_reindex_in_a_read_only_folder_says_the_original_is_kept(tmp_path, monkeypatch, capsys):
    bag, mcap = _died(tmp_path)
    before = mcap.read_bytes()

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(args[0]) if args else None)

    monkeypatch.setattr(reindex_module, "McapWriter", read_only)
    monkeypatch.setattr(Path, "unlink", read_only)   # on a read-only mount even an absent file's unlink fails
    assert main(["reindex", str(bag)]) == 1
    monkeypatch.undo()
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1, errors
    assert "Read-only file system" in errors[0] and f"{mcap} is left unchanged" in errors[0]
    assert mcap.read_bytes() == before


def test_a_metadata_yaml_naming_one_file_many_times_reads_it_once(tmp_path, capsys):
    bag = write_mcap_bag(tmp_path / "dup", frames=3)
    reference, damage = read_all(bag)
    meta = bag / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    listed = info["rosbag2_bagfile_information"]["relative_file_paths"]
    info["rosbag2_bagfile_information"]["relative_file_paths"] = listed * 500
    meta.write_text(yaml.safe_dump(info))
    assert read_all(bag) == (reference, damage)
    assert main(["info", str(bag)]) == 0
    counts = [line.split()[-1] for line in capsys.readouterr().out.splitlines() if "msg/Image " in line]
    assert counts == ["3", "3"]


def _png_header_only(width: int, height: int) -> bytes:
    """A png whose IHDR announces width x height (8-bit RGB) with one tiny IDAT: OpenCV sizes its
    buffer from the header."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
            + chunk(b"IEND", b""))


def _pairs_folder(tmp_path: Path) -> Path:
    import cv2
    import numpy as np

    folder = tmp_path / "pairs"
    folder.mkdir()
    image = np.random.default_rng(3).integers(0, 256, (32, 64, 3), dtype=np.uint8)
    for n in range(2):
        cv2.imwrite(str(folder / f"{n:03d}_left.png"), image)
        cv2.imwrite(str(folder / f"{n:03d}_right.png"), np.roll(image, -4, axis=1))
    (tmp_path / "calib.yaml").write_text("fx: 50\ncx: 31.5\ncy: 15.5\nbaseline: 0.5\n")
    return folder


def test_convert_pairs_refuses_an_image_over_the_pixel_limit_without_decoding(tmp_path, capsys):
    folder = _pairs_folder(tmp_path)
    bomb = _png_header_only(20000, 20000)
    (folder / "000_left.png").write_bytes(bomb)
    (folder / "000_right.png").write_bytes(bomb)
    out = tmp_path / "out"
    calib = tmp_path / "calib.yaml"
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(out)]) == 1
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1 and errors[0].startswith(f"error: {folder / '000_left.png'}: a 20000x20000 image")
    assert "refused without decoding" in errors[0]
    assert not out.exists()


@pytest.mark.parametrize("rate", ["1e-20", "inf", "1e300"])
def test_convert_pairs_rate_whose_stamps_do_not_fit_is_one_error_line(tmp_path, capsys, rate):
    folder = _pairs_folder(tmp_path)
    out = tmp_path / "out"
    code = main(["convert", "pairs", str(folder), "--calib", str(tmp_path / "calib.yaml"), "-o", str(out),
                 "--rate", rate])
    captured = capsys.readouterr()
    assert code == 1
    assert len(_errors(captured.err)) == 1 and "--rate" in _errors(captured.err)[0], captured.err
    assert "Traceback" not in captured.err
    assert not out.exists()


@pytest.mark.parametrize("option, value", [("--start-offset", "1e300"), ("--start-offset", "nan"),
                                           ("--start-offset", "-5"), ("--delay", "nan"), ("--delay", "inf"),
                                           ("--wait-for-subscribers", "nan")])
def test_play_durations_out_of_range_are_one_error_line_before_ros_starts(tmp_path, capsys, option, value):
    bag = write_mcap_bag(tmp_path / "small", frames=2)
    assert main(["play", str(bag), option, value]) == 2
    captured = capsys.readouterr()
    errors = _errors(captured.err)
    assert len(errors) == 1 and errors[0].startswith(f"error: {option} must be"), captured.err
    assert "published" not in captured.err
