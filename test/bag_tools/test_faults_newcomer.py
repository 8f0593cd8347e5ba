"""Fault catalogue for issue 26's newcomer features, attacked as a hostile user and world would:
`ccnext-bag process --preview FILE.mp4`, `ccnext-eval --compare` on odd files, `ccnext-bench model
--threads` and `scripts/bench_depth_node.py --rate/--threads`. Each test failed on the code before
its fix:

- test_a_preview_name_that_is_not_utf8_is_one_usage_error: OpenCV's VideoWriter died of SIGSEGV on
  the name (exit 139) and left the output bag without its metadata.yaml.
- test_a_preview_at_the_output_bags_path_is_refused_before_anything_is_written: ``-o x.mp4 --preview
  x.mp4`` wrote a pair, then failed with "OpenCV cannot write ... there" and left the output.
- test_a_preview_that_cannot_be_opened_leaves_no_output: a video OpenCV cannot open (a full disk, a
  codec refusal) failed the run after its first pair counted, so the output bag stayed and the same
  command after the fix stopped at "output exists".
- test_a_preview_whose_write_fails_is_an_error_and_removed: VideoWriter.write reports nothing; on a
  full disk the run said "preview: p.mp4 (20 frames ...)" with exit 0 and left an unreadable file
  (no moov atom) in the way of the next run.
- test_a_preview_of_images_wider_than_the_codec_allows_is_scaled: a left image 4096 px or wider
  (a frame of 8192 px; MPEG-4 part 2 stops at 8191) failed the run after its first pair.
- test_a_preview_name_with_control_characters_is_printed_escaped: the "preview:" and "output:" lines
  wrote a terminal escape sequence from the name raw.
- test_compare_refuses_files_that_are_not_csv_files: /dev/zero filled the memory (4 GB in 5 s), a
  FIFO blocked forever, a non-UTF-8 file's error did not name it.
- test_compare_without_a_comparable_metric_is_one_error: files sharing images but no finite metric
  column (NaN/inf values, other column names) printed an empty table with exit 0.
- test_bench_threads_over_the_nodes_bound_is_refused: ``--threads 99999999`` died of SIGSEGV in
  torch.set_num_threads.
- test_bench_depth_node_refuses_rates_that_are_not_finite: ``--rate nan`` / ``inf`` passed the check
  and ended in a traceback once the node was running; ``--threads 300`` started a node the node's
  own bound (256) refuses.

- test_bench_depth_node_refuses_durations_and_sizes_with_one_line: `--seconds -1` and `--size 640`
  ended in tracebacks.
- test_a_preview_killed_mid_video_leaves_nothing_in_the_way: SIGKILL mid-video left an unreadable
  FILE.mp4 (no index) that stopped the next run at "exists already"; frames now go to a hidden
  .FILE.partial.mp4, renamed when the index is written.
- test_a_run_stopped_before_its_first_pair_removes_its_output: SIGINT before the first pair kept the
  empty output bag, so the same command stopped at "output exists".

- test_an_output_a_killed_run_left_is_named_with_the_way_out: after a SIGKILL mid-run the bare
  "output exists already" gave no way out; the line now names the killed bag and `ccnext-bag reindex`.

Cases that held before and stay as guards: a preview inside the output folder, --compare on a
folder, --rate -1.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import cv2
import pytest
from small_bags import write_mcap_bag

from ccnext_core.evaluation import bench
from ccnext_core.evaluation.evaluate import main as eval_main
from ccnext_core.scenes.sample import SceneConfig

pytest.importorskip("rclpy")

from ccnext_ros.bag import preview as preview_module  # noqa: E402
from ccnext_ros.bag.cli import main  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"          # 20 pairs of 640x192, 10 Hz
PARAMS = ["--params-file", str(REPO / "bags" / "synthetic_stereo.params.yaml"), "--outputs", "depth",
          "--quiet"]


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def _frame_count(path: Path) -> int:
    capture = cv2.VideoCapture(str(path))
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else 0
    finally:
        capture.release()


def test_a_preview_name_that_is_not_utf8_is_one_usage_error(tmp_path, capsys):
    out, video = tmp_path / "out", os.fsdecode(bytes(tmp_path) + b"/\xff\xfe.mp4")
    assert main(["process", str(SAMPLE), "-o", str(out), "--preview", video, *PARAMS]) == 2
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1 and "not valid UTF-8" in errors[0] and "\udcff" not in errors[0]
    assert not out.exists()


@pytest.mark.parametrize("where", ["the output itself", "inside the output"])
def test_a_preview_at_the_output_bags_path_is_refused_before_anything_is_written(tmp_path, capsys, where):
    out = tmp_path / "run.mp4"
    video = out if where == "the output itself" else out / "depth.mp4"
    code = main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS])
    errors = _errors(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1, errors
    assert not out.exists()


def test_a_preview_that_cannot_be_opened_leaves_no_output(tmp_path, capsys, monkeypatch):
    real = cv2.VideoWriter

    def refused(*args):   # as OpenCV answers on a full disk or a size its codec refuses
        return real()

    monkeypatch.setattr(preview_module.cv2, "VideoWriter", refused)
    out, video = tmp_path / "out", tmp_path / "depth.mp4"
    code = main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS])
    errors = _errors(capsys.readouterr().err)
    assert code != 0 and len(errors) == 1 and "--preview" in errors[0]
    assert not out.exists() and not video.exists()
    monkeypatch.undo()
    assert main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS]) == 0
    assert _frame_count(video) == 20


def test_a_preview_whose_write_fails_is_an_error_and_removed(tmp_path, capsys, monkeypatch):
    real = cv2.VideoWriter

    class DiskFills:
        """A VideoWriter whose disk fills before the index is written (what a 2 MB tmpfs did)."""

        def __init__(self, path, *args):
            self._path, self._writer = path, real(path, *args)

        def __getattr__(self, name):
            return getattr(self._writer, name)

        def release(self):
            self._writer.release()
            size = os.path.getsize(self._path)
            with open(self._path, "r+b") as handle:
                handle.truncate(size // 3)

    monkeypatch.setattr(preview_module.cv2, "VideoWriter", DiskFills)
    out, video = tmp_path / "out", tmp_path / "depth.mp4"
    code = main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS])
    captured = capsys.readouterr()
    errors = _errors(captured.err)
    assert code == 1 and len(errors) == 1 and "could not be written whole" in errors[0], captured.err
    assert f"{out} holds the 20 intact pairs" in errors[0]
    assert "preview: " not in captured.out
    assert not video.exists()            # the next run is not stopped by a broken file
    assert (out / "metadata.yaml").is_file()


def test_a_preview_of_images_wider_than_the_codec_allows_is_scaled(tmp_path, capsys):
    width, height = 4200, 32
    bag = write_mcap_bag(tmp_path / "wide", frames=2, config=SceneConfig(
        width=width, height=height, fx=200.0, fy=200.0, cx=(width - 1) / 2, cy=(height - 1) / 2))
    out, video = tmp_path / "out", tmp_path / "wide.mp4"
    code = main(["process", str(bag), "-o", str(out), "--preview", str(video), "--outputs", "depth",
                 "--param", "disparity_range=16", "--param", "correlation_window_size=5", "--quiet"])
    assert code == 0, capsys.readouterr().err
    capture = cv2.VideoCapture(str(video))
    try:
        frame_width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        frame_height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()
    assert count == 2 and frame_width <= preview_module.MAX_SIDE and frame_width > 8000
    assert frame_height % 2 == 0


def test_a_preview_name_with_control_characters_is_printed_escaped(tmp_path, capsys):
    out, video = tmp_path / "out\x1b[2J", tmp_path / "depth\x1b[31m.mp4"
    assert main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS]) == 0
    stdout = capsys.readouterr().out
    assert "\x1b" not in stdout and "preview: " in stdout and "output: " in stdout
    assert _frame_count(video) == 20


@pytest.fixture
def ok_csv(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("image,abs_rel\na,0.1\nb,0.2\nc,0.3\n")
    return path


@pytest.mark.parametrize("kind", ["character device", "fifo", "not utf-8", "folder"])
def test_compare_refuses_files_that_are_not_csv_files(tmp_path, capsys, ok_csv, kind):
    other = tmp_path / "other.csv"
    if kind == "character device":
        other = Path("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(other)
    elif kind == "not utf-8":
        other.write_bytes(b"\xff\xfe\x00image,abs_rel\n")
    else:
        other.mkdir()
    assert eval_main(["--compare", str(ok_csv), str(other)]) == 2
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1 and str(other) in errors[0], errors


@pytest.mark.parametrize("text", ["image,abs_rel\na,nan\nb,inf\nc,0.3\n",       # no two finite values
                                  "image,other\na,0.1\nb,0.2\nc,0.3\n",         # no column in common
                                  "image,abs\x1brel\na,0.1\nb,0.2\nc,0.3\n",    # a name with an escape
                                  "image\na\nb\nc\n"])                          # no metric at all
def test_compare_without_a_comparable_metric_is_one_error(tmp_path, capsys, ok_csv, text):
    other = tmp_path / "other.csv"
    other.write_text(text)
    assert eval_main(["--compare", str(ok_csv), str(other)]) == 2
    captured = capsys.readouterr()
    errors = _errors(captured.err)
    assert len(errors) == 1 and "no metric" in errors[0] and "\x1b" not in captured.err
    assert captured.out == ""


def test_bench_threads_over_the_nodes_bound_is_refused(capsys):
    for bad in ("99999999", "1,257"):
        with pytest.raises(ValueError, match="from 1 to 256"):
            bench.parse_thread_counts(bad)
    assert bench.parse_thread_counts("256") == [256]
    assert bench.main(["model", "--threads", "99999999"]) == 2
    assert _errors(capsys.readouterr().err)[0].startswith("error: --threads")


def _bench_depth_node():
    script = REPO / "scripts" / "bench_depth_node.py"
    spec = importlib.util.spec_from_file_location("bench_depth_node", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("args", [["--rate", "nan"], ["--rate", "inf"], ["--rate", "1,nan"],
                                  ["--threads", "300"], ["--rate", "-1"]])
def test_bench_depth_node_refuses_rates_that_are_not_finite(capsys, args):
    assert _bench_depth_node().main(args) == 2     # before any node is started
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1 and "--rate" in errors[0]


@pytest.mark.parametrize("args, named", [
    (["--seconds", "-1"], "--seconds"), (["--warmup", "inf"], "--warmup"), (["--size", "640"], "--size"),
    (["--input-size", "0x192"], "--size")])
def test_bench_depth_node_refuses_durations_and_sizes_with_one_line(capsys, args, named):
    """`--seconds -1` and `--size 640` ended in tracebacks (hostile pass of issue 26)."""
    assert _bench_depth_node().main(args) == 2     # before any node is started
    errors = _errors(capsys.readouterr().err)
    assert len(errors) == 1 and named in errors[0]


def test_a_preview_killed_mid_video_leaves_nothing_in_the_way(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    video = tmp_path / "depth.mp4"
    partial = tmp_path / ".depth.partial.mp4"
    tool = str(Path(sys.executable).parent / "ccnext-bag")
    process = subprocess.Popen([tool, "process", str(SAMPLE), "-o", str(tmp_path / "killed"), "--preview",
                                str(video), *PARAMS], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.stat().st_size > 0) and time.monotonic() < deadline:
        assert process.poll() is None, "the run ended before its video was started"
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    assert not video.exists()   # only the hidden partial file is left
    again = ["process", str(SAMPLE), "-o", str(tmp_path / "again"), "--preview", str(video), *PARAMS]
    assert main(again) == 0
    assert _frame_count(video) == 20 and not partial.exists()


def test_a_run_stopped_before_its_first_pair_removes_its_output(tmp_path, monkeypatch):
    import signal

    from ccnext_ros.bag import signals

    install = signals.StopRequest.install

    def stopped_at_once(self):   # a SIGINT that came before the first message was read
        install(self)
        self.signum = signal.SIGINT
        return self

    monkeypatch.setattr(signals.StopRequest, "install", stopped_at_once)
    out = tmp_path / "out"
    assert main(["process", str(SAMPLE), "-o", str(out), *PARAMS]) == 130
    assert not out.exists()


def test_an_output_a_killed_run_left_is_named_with_the_way_out(tmp_path, capsys):
    """Hostile pass of issue 26: after a SIGKILL mid-run the output bag (no metadata.yaml, no summary)
    stopped the same command at a bare "output exists already"; the line now says what it is and
    how to recover or restart, and the command it names works."""
    killed = write_mcap_bag(tmp_path / "out", frames=4)
    (killed / "metadata.yaml").unlink()
    mcap = next(killed.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-200])   # summary and footer gone, as a killed writer leaves it
    assert main(["process", str(SAMPLE), "-o", str(killed), *PARAMS]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"error: {killed}: output exists already, not overwriting (a bag without "
                           "metadata.yaml") and f"`ccnext-bag reindex {killed}` recovers" in line, line
    assert main(["reindex", str(killed)]) == 0 and (killed / "metadata.yaml").exists()
    capsys.readouterr()
    assert main(["process", str(SAMPLE), "-o", str(killed), *PARAMS]) == 2   # a whole bag: the plain line
    assert capsys.readouterr().err.strip().endswith("output exists already, not overwriting")
