"""`ccnext-bag process --preview FILE.mp4` (and `make demo`'s depth.mp4): a video of the depth.

One frame per processed pair, in the order the pairs are written: the left image beside its depth
coloured on the demo's scale (`pictures.side_by_side_frame`: turbo on inverse depth, invalid pixels
grey, the matcher's unsearched margin hatched), the colour bar in metres and the legend below, the
left image's stamp in its title. The colour scale is fixed at the first pair's `depth_limits` (within
min/max_depth), so that a colour means the same depth in every frame. OpenCV's VideoWriter writes it
(MPEG-4 part 2, fourcc ``mp4v``); the frame rate is the bag's pair rate (`pair_rate`).
Frame size: 2 W x (H + the title strip, colour bar and legend), H and W of the left image, scaled down
to MAX_SIDE px per side where larger (the codec's limit).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ccnext_core.bags.io import BagReader
from ccnext_core.errors import CCNeXtError
from ccnext_core.evaluation import pictures
from ccnext_core.paths import kind_of, shown_path
from ccnext_core.stereo.image_encoding import decode_image_message

FOURCC = "mp4v"
DEFAULT_FPS = 10.0           # a bag with one left image (no rate to measure)
FPS_RANGE = (1.0, 120.0)     # a rate outside it (a bag of sparse stamps) is clipped into it
MAX_SIDE = 8190              # FFmpeg's MPEG-4 part 2 refuses a side over 8191 px; frames are scaled to fit


class PreviewError(CCNeXtError):
    """The preview video cannot be written where asked (a user mistake, or the codec refused)."""


def check_preview_path(path: str | os.PathLike) -> Path:
    """``path`` for a new video: a ``.mp4`` name in an existing folder, nothing there yet (a file is
    not overwritten, like every output of the tool); PreviewError naming it otherwise. A folder, a
    FIFO, a device and a symbolic link (dangling too) are refused without being opened."""
    p = Path(path)
    shown = shown_path(p)
    try:   # OpenCV's VideoWriter takes a str and crashed (SIGSEGV) on undecodable bytes in it
        str(p).encode("utf-8")
    except UnicodeEncodeError as err:
        raise PreviewError(f"--preview {shown}: the name is not valid UTF-8, which OpenCV cannot open; "
                           "rename it") from err
    if p.suffix.lower() != ".mp4":
        raise PreviewError(f"--preview {shown}: the video is MPEG-4 ({FOURCC}); name it FILE.mp4")
    try:
        info = p.lstat()
    except FileNotFoundError:
        info = None
    if info is not None:
        if stat.S_ISLNK(info.st_mode):
            raise PreviewError(f"--preview {shown}: a symbolic link; give the path of a new file")
        if not stat.S_ISREG(info.st_mode):
            raise PreviewError(f"--preview {shown}: {kind_of(info.st_mode)}, not a new file")
        raise PreviewError(f"--preview {shown}: exists already, not overwriting")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise PreviewError(f"--preview {shown}: the folder {shown_path(parent)} does not exist")
    return p


def pair_rate(bag: str | os.PathLike, left_topic: str) -> float:
    """Pairs per second of ``bag``: the left camera's messages over the bag's log-time span, minus
    one (N images span N - 1 periods), clipped to FPS_RANGE; DEFAULT_FPS for a single image."""
    with BagReader(bag) as reader:
        count = next((t.count for t in reader.topics if t.topic == left_topic), 0)
        span_s = (reader.end_ns - reader.start_ns) / 1e9 if reader.topics else 0.0
    if count < 2 or span_s <= 0:
        return DEFAULT_FPS
    return float(np.clip((count - 1) / span_s, *FPS_RANGE))


def depth_metres(msg: Any) -> np.ndarray:
    """(H, W) float32 metres, NaN invalid, of a depth Image (32FC1 metres or 16UC1 millimetres, 0 =
    invalid), as the node and `ccnext-bag process` write it."""
    values = decode_image_message(msg)
    if values.dtype == np.uint16:
        depth = values.astype(np.float32) / 1000.0
        depth[values == 0] = np.nan
        return depth
    return np.asarray(values, np.float32)


class PreviewWriter:
    """Frames into ``path`` as pairs come (`add`); the file is created at the first frame, so a run
    that processes no pair leaves none. ``frames``: how many were written; ``fps``: the rate.

    The frames go to a hidden ``.<name>.partial.mp4`` beside ``path``, renamed to ``path`` when `close`
    has written the index: a run killed mid-video (SIGKILL) leaves no unreadable ``path`` that would
    stop the next run at "exists already"."""

    def __init__(self, path: str | os.PathLike, fps: float, backend: str = "",
                 min_depth: float | None = None, max_depth: float | None = None) -> None:
        self.path, self.fps, self.backend = Path(path), float(fps), backend
        self.partial = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        self.min_depth, self.max_depth = min_depth, max_depth
        self.frames = 0
        self.size: tuple[int, int] | None = None       # (width, height) of every frame
        self._writer: Any = None
        self._scale: tuple[float, float] | None = None
        self._lines = 0
        self._first_stamp: int | None = None
        self._drawn_size: tuple[int, int] | None = None   # (width, height) before the even-height pad

    def add(self, pair: Any, outputs: Any) -> None:
        """One processed pair: ``pair`` a StereoPair of Frames, ``outputs`` its DepthOutputs (with depth)."""
        if outputs.depth is None:
            raise PreviewError("--preview draws the depth output; add depth to --outputs")
        depth = depth_metres(outputs.depth)
        left = cv2.cvtColor(pair.left.rgb, cv2.COLOR_RGB2BGR)
        if left.shape[:2] != depth.shape:
            left = cv2.resize(left, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        stamp = int(pair.left_stamp)
        if self._writer is None:
            self._open(depth, stamp)
        near, far = self._scale
        since = (stamp - self._first_stamp) / 1e9
        left_title = f"left, stamp {stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d} s (t = {since:.2f} s)"
        depth_title = f"depth{', ' + self.backend if self.backend else ''}, frame {self.frames}"
        frame = pictures.side_by_side_frame(left, depth, near, far, left_title, depth_title, self._lines)
        width, height = self.size
        if frame.shape[1::-1] != self._drawn_size:   # over MAX_SIDE: scaled down to the codec's limit
            frame = cv2.resize(frame, self._drawn_size, interpolation=cv2.INTER_AREA)
        if frame.shape[:2] != (height, width):   # odd heights padded: MPEG-4 codecs want even sizes
            frame = np.vstack([frame, np.zeros((height - frame.shape[0], width, 3), np.uint8)])
        self._writer.write(frame)
        self.frames += 1

    def _open(self, depth: np.ndarray, stamp: int) -> None:
        self._scale = pictures.depth_limits(depth, min_depth=self.min_depth, max_depth=self.max_depth)
        self._lines = pictures.side_by_side_legend_lines(depth.shape[1])
        self._first_stamp = stamp
        height = (pictures.TITLE_HEIGHT + depth.shape[0] + pictures.COLOUR_BAR_HEIGHT
                  + self._lines * pictures.LEGEND_LINE_HEIGHT)
        width = 2 * depth.shape[1]
        scale = min(1.0, MAX_SIDE / max(width, height))
        self._drawn_size = (max(2, round(width * scale) // 2 * 2), max(1, round(height * scale)))
        self.size = (self._drawn_size[0], self._drawn_size[1] + self._drawn_size[1] % 2)
        if os.path.lexists(self.partial):   # a killed run's: ours by name; a link is removed, not followed
            if self.partial.is_dir() and not self.partial.is_symlink():
                raise PreviewError(f"--preview {shown_path(self.path)}: {shown_path(self.partial)} is a "
                                   "folder in the way of the video being written; remove it")
            self.partial.unlink()
        writer = cv2.VideoWriter(str(self.partial), cv2.VideoWriter_fourcc(*FOURCC), self.fps, self.size)
        if not writer.isOpened():
            raise PreviewError(f"--preview {shown_path(self.path)}: OpenCV cannot write an {FOURCC} video "
                               "there")
        self._writer = writer

    def close(self) -> None:
        """Finish the file (its index is written here) and give it its name; nothing when no frame came."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            os.replace(self.partial, self.path)

    def readable_frames(self) -> int:
        """Frames OpenCV reads back from the closed file: ``frames`` when it is whole, fewer (0) when a
        write failed, e.g. on a full disk (VideoWriter.write reports nothing; the file lacks its index)."""
        capture = cv2.VideoCapture(str(self.path))
        try:
            return int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) if capture.isOpened() else 0
        finally:
            capture.release()


__all__ = ["FOURCC", "MAX_SIDE", "PreviewError", "PreviewWriter", "check_preview_path", "depth_metres",
           "pair_rate"]
