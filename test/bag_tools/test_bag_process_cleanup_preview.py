"""`ccnext-bag process`: a failed run leaves nothing behind (issue 26 item 7), and ``--preview FILE.mp4``
(item 3). Each test failed on the code before the change:

- test_a_run_that_writes_no_pair_removes_its_output_and_the_fixed_command_runs: no pairs, a wrong
  mask, a sync that never matches and bad parameters left the empty output bag, so that the same
  command with the fix stopped at "output exists already".
- test_an_output_folder_that_existed_is_never_removed / test_a_fleet_run_of_failed_inputs_removes_only_
  the_folders_it_created: OUT_DIR (and .partial) made by a run of failed inputs stayed; one that was
  there before stays.
- test_preview_*: the option did not exist.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ccnext_core.bags.io import BagReader, BagWriter
from ccnext_core.evaluation import pictures
from ccnext_ros.bag.cli import main

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"          # 20 pairs of 640x192, 10 Hz
BARE = REPO / "bags" / "synthetic_kitti_bare.mcap"   # per-camera stamps: exact sync never matches
PARAMS = ["--params-file", str(REPO / "bags" / "synthetic_stereo.params.yaml"), "--outputs", "depth",
          "--quiet"]


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def _without_right_images(path: Path) -> Path:
    """The sample bag with every right image left out (its topic still declared): no pair at all."""
    with BagReader(SAMPLE) as reader, BagWriter(path) as writer:
        for t in reader.topics:
            writer.add_topic(t.topic, t.msgtype)
        for raw in reader.messages():
            if raw.topic != "/stereo/right/image_rect":
                writer.write(raw.topic, raw.log_time_ns, raw.data)
    return path


def _cases(tmp_path: Path) -> dict[str, tuple[list[str], list[str]]]:
    """cause -> (failing arguments, the same arguments fixed)."""
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.full((10, 10), 255, np.uint8))   # the left images are 640x192
    lonely = _without_right_images(tmp_path / "lonely")
    return {
        "no pairs": ([str(lonely)], [str(SAMPLE)]),
        "wrong mask": ([str(SAMPLE), "--param", f"mask_image={mask}"], [str(SAMPLE)]),
        "sync never matches": ([str(BARE)], [str(BARE), "--approximate-sync"]),
        "bad params: max_image_pixels": ([str(SAMPLE), "--param", "max_image_pixels=100000"], [str(SAMPLE)]),
        "bad params: disparity_range": ([str(SAMPLE), "--param", "disparity_range=1024"], [str(SAMPLE)]),
    }


@pytest.mark.parametrize("cause", ["no pairs", "wrong mask", "sync never matches",
                                   "bad params: max_image_pixels", "bad params: disparity_range"])
def test_a_run_that_writes_no_pair_removes_its_output_and_the_fixed_command_runs(tmp_path, capsys, cause):
    failing, fixed = _cases(tmp_path)[cause]
    out = tmp_path / "out"
    code = main(["process", *failing, "-o", str(out), *PARAMS])
    captured = capsys.readouterr()
    errors = _errors(captured.err)
    assert code != 0 and len(errors) == 1, captured.err
    assert "Traceback" not in captured.err
    assert not os.path.lexists(out), f"{cause}: the output of a run without pairs is left"
    assert f"{out} holds" not in errors[0] and "output: " not in captured.out
    assert main(["process", *fixed, "-o", str(out), *PARAMS]) == 0, capsys.readouterr().err
    assert (out / "metadata.yaml").is_file()


def test_an_output_folder_that_existed_is_never_removed(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["process", str(BARE), "-o", str(out), *PARAMS]) == 2
    assert "output exists already" in _errors(capsys.readouterr().err)[0]
    assert (out / "keep.txt").read_text() == "mine"


def test_a_symbolic_link_as_the_output_is_not_followed_by_the_cleanup(tmp_path, capsys):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    link = tmp_path / "out"
    link.symlink_to(target, target_is_directory=True)
    assert main(["process", str(BARE), "-o", str(link), *PARAMS]) == 2   # exists: refused, untouched
    assert link.is_symlink() and (target / "keep.txt").read_text() == "mine"
    from ccnext_ros.bag import cli

    assert cli._remove_own_output(str(link), [link.lstat()]) is False   # the cleanup never goes through it
    assert link.is_symlink() and (target / "keep.txt").read_text() == "mine"


def test_a_run_failing_before_its_output_exists_never_removes_another_runs(tmp_path, capsys, monkeypatch):
    """Two runs on one -o: the second passes the "exists" check, then the first creates the folder; the
    second's failure ("output exists already" from its writer) must not remove the first's output."""
    from ccnext_ros.bag import cli, process

    out = tmp_path / "out"
    real = process.process_bag

    def first_run_meanwhile(bag, out_path, *args, **kwargs):
        Path(out_path).mkdir()
        (Path(out_path) / "theirs.mcap").write_bytes(b"x")
        return real(bag, out_path, *args, **kwargs)

    monkeypatch.setattr(process, "process_bag", first_run_meanwhile)
    code = main(["process", str(SAMPLE), "-o", str(out), *PARAMS])
    assert code != 0 and len(_errors(capsys.readouterr().err)) == 1
    assert (out / "theirs.mcap").read_bytes() == b"x"
    assert cli._remove_own_output(str(out), []) is False


def _two_bare_bags(folder: Path) -> Path:
    folder.mkdir()
    for name in ("a", "b"):
        shutil.copyfile(BARE, folder / f"{name}.mcap")
    return folder


def test_a_fleet_run_of_failed_inputs_removes_only_the_folders_it_created(tmp_path, capsys):
    inputs = _two_bare_bags(tmp_path / "in")
    out = tmp_path / "out"
    assert main(["process", str(inputs), "-o", str(out), *PARAMS]) == 1
    captured = capsys.readouterr()
    assert len(_errors(captured.err)) == 2 and f"nothing was written: {out} removed" in captured.out
    assert not os.path.lexists(out)
    assert main(["process", str(inputs), "-o", str(out), *PARAMS, "--approximate-sync"]) == 0
    assert (out / "a" / "metadata.yaml").is_file() and (out / "manifest.jsonl").is_file()

    there = tmp_path / "there"   # a folder of the user's: left, and its own .partial too
    (there / ".partial").mkdir(parents=True)
    assert main(["process", str(inputs), "-o", str(there), *PARAMS]) == 1
    assert (there / ".partial").is_dir()


def test_a_single_bag_with_jobs_leaves_no_partial_folder_beside_the_output(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["process", str(BARE), "-o", str(out), "--jobs", "2", *PARAMS]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --preview -----------------------------------------------------------------------------------------

def _video(path: Path) -> tuple[int, int, int, float, list[np.ndarray]]:
    """(frames counted by reading, width, height, fps, the frames) of a video OpenCV opens."""
    capture = cv2.VideoCapture(str(path))
    assert capture.isOpened(), path
    width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = capture.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return len(frames), width, height, fps, frames


def test_preview_has_one_frame_per_processed_pair_of_the_right_size(tmp_path, capsys):
    out, video = tmp_path / "out", tmp_path / "depth.mp4"
    assert main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS]) == 0
    stdout = capsys.readouterr().out
    assert "pairs processed: 20" in stdout and f"preview: {video} (20 frames at 10 fps)" in stdout
    count, width, height, fps, frames = _video(video)
    lines = pictures.side_by_side_legend_lines(640)
    expected = pictures.TITLE_HEIGHT + 192 + pictures.COLOUR_BAR_HEIGHT + lines * pictures.LEGEND_LINE_HEIGHT
    assert (count, width, height) == (20, 2 * 640, expected + expected % 2)
    assert fps == pytest.approx(10.0)
    # the right half holds the depth: sgbm's unsearched margin hatched, invalid pixels grey somewhere
    depth_half = frames[10][pictures.TITLE_HEIGHT:pictures.TITLE_HEIGHT + 192, 640:]
    grey = np.abs(depth_half.astype(int) - pictures.INVALID_BGR).max(axis=2) < 12
    assert grey.any()


def test_preview_of_a_run_without_pairs_leaves_no_file(tmp_path, capsys):
    video = tmp_path / "depth.mp4"
    assert main(["process", str(BARE), "-o", str(tmp_path / "out"), "--preview", str(video), *PARAMS]) == 1
    assert not video.exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["folder", "fifo", "symlink", "dangling symlink", "existing file",
                                  "not mp4", "no folder"])
def test_preview_path_is_checked_like_every_output(tmp_path, capsys, kind):
    video = tmp_path / "depth.mp4"
    if kind == "folder":
        video.mkdir()
    elif kind == "fifo":
        os.mkfifo(video)
    elif kind == "symlink":
        (tmp_path / "real.mp4").write_bytes(b"x")
        video.symlink_to(tmp_path / "real.mp4")
    elif kind == "dangling symlink":
        video.symlink_to(tmp_path / "nowhere.mp4")
    elif kind == "existing file":
        video.write_bytes(b"mine")
    elif kind == "not mp4":
        video = tmp_path / "depth.avi"
    else:
        video = tmp_path / "missing" / "depth.mp4"
    out = tmp_path / "out"
    code = main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS])
    errors = _errors(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "--preview" in errors[0], errors
    assert not out.exists()
    if kind == "existing file":
        assert video.read_bytes() == b"mine"
    if kind == "symlink":
        assert (tmp_path / "real.mp4").read_bytes() == b"x"


@pytest.mark.parametrize("extra", [["--jobs", "2"], ["--split-seconds", "1"], ["--rigs", "auto"],
                                   ["--outputs", "disparity"]])
def test_preview_refuses_what_it_cannot_draw_in_pair_order(tmp_path, capsys, extra):
    out, video = tmp_path / "out", tmp_path / "depth.mp4"
    code = main(["process", str(SAMPLE), "-o", str(out), "--preview", str(video), *PARAMS, *extra])
    errors = _errors(capsys.readouterr().err)
    assert code == 2 and len(errors) == 1 and "--preview" in errors[0], errors
    assert not out.exists() and not video.exists()


# oversized images (item 1) -------------------------------------------------------------------------

@pytest.mark.parametrize("bag, line", [
    ("synthetic_stereo_compressed",
     "compressed image of 640x192 = 0.12 MP is over max_image_pixels (0.10 MP); refused without decoding"),
    ("synthetic_stereo", "image of 640x192 = 0.12 MP is over max_image_pixels (0.10 MP); image dropped"),
])
def test_an_oversized_image_gets_the_line_depth_node_md_documents(tmp_path, capsys, bag, line):
    """The CompressedImage line was the raw image's, and one decimal made it "0.1 MP is over (0.1 MP)"."""
    code = main(["process", str(REPO / "bags" / bag), "-o", str(tmp_path / "out"), *PARAMS,
                 "--param", "max_image_pixels=100000"])
    err = capsys.readouterr().err
    assert code == 1
    assert f"{line}" in err, err


def test_megapixels_never_show_an_image_as_small_as_its_bound():
    from ccnext_core.stereo.image_encoding import megapixels

    for limit in (1, 999, 1000, 100_000, 122_879, 16_777_216, 2_147_483_647):
        for extra in (1, 7, 500, 49_999, 10_000_000):
            shown, bound = megapixels(limit + extra, limit)
            assert float(shown.split()[0]) > float(bound.split()[0]) > 0, (limit, extra, shown, bound)
