"""What a training run leaves for people to look at, written by rank 0 only.

* ``train_log.jsonl``: one JSON object per line: a ``{"event": "start", "world_size": ...}`` record
  per (re)start, logged steps, ``{"event": "profile", ...}``, and one epoch summary per epoch
  (training means, validation loss / EPE / AbsRel).
* ``train_curves.png``, redrawn every epoch: training loss terms and validation loss, validation EPE
  (px) and AbsRel per epoch (drawn with OpenCV: no plotting dependency).
* ``val_error_epoch_NNN.png``: one validation pair's error map per epoch, in ccnext-eval's style
  (``evaluate.error_map_picture``: input, predicted inverse depth, AbsRel map).
* TensorBoard event files under ``tensorboard/`` when the optional ``tensorboard`` package is importable.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

CURVE_PANELS = (("loss", ("train_loss", "train_photometric", "val_loss", "val_photometric")),
                ("EPE px", ("val_epe",)), ("AbsRel", ("val_abs_rel",)))
_COLOURS = ((200, 60, 30), (30, 140, 230), (40, 160, 40), (150, 50, 170))   # BGR
_STEP_TERMS = ("loss", "photometric", "smoothness", "supervised")


def _tensorboard_writer(folder: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(folder))


def draw_curves(epochs: list[dict[str, float]], panel_size: tuple[int, int] = (420, 260)) -> np.ndarray:
    """(H, W*panels, 3) uint8 BGR line plots of the epoch summaries (``CURVE_PANELS``); series with no
    finite value are left out, a panel without any says so."""
    width, height = panel_size
    margin_left, margin, legend = 64, 24, 18
    panels = []
    for title, keys in CURVE_PANELS:
        panel = np.full((height, width, 3), 255, np.uint8)
        series = {k: [(e["epoch"], e[k]) for e in epochs if math.isfinite(e.get(k, math.nan))] for k in keys}
        series = {k: v for k, v in series.items() if v}
        cv2.putText(panel, title, (margin_left, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x0, x1 = margin_left, width - margin
        y0, y1 = margin + legend * len(series), height - margin
        cv2.rectangle(panel, (x0, y0), (x1, y1), (0, 0, 0), 1)
        if not series:
            cv2.putText(panel, "no data", (x0 + 10, (y0 + y1) // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        (90, 90, 90), 1, cv2.LINE_AA)
            panels.append(panel)
            continue
        xs = [x for v in series.values() for x, _ in v]
        ys = [y for v in series.values() for _, y in v]
        xmin, xmax = min(xs), max(max(xs), min(xs) + 1)
        ymin, ymax = min(ys), max(ys)
        if ymax - ymin < 1e-12:
            ymin, ymax = ymin - 0.5 * abs(ymin or 1), ymax + 0.5 * abs(ymax or 1)
        for value, y in ((ymax, y0), (ymin, y1)):
            cv2.putText(panel, f"{value:.3g}", (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                        cv2.LINE_AA)
        cv2.putText(panel, f"epoch {xmin:g}..{xmax:g}", (x0, height - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
        for number, (key, values) in enumerate(series.items()):
            colour = _COLOURS[number % len(_COLOURS)]
            points = np.array([(x0 + (x - xmin) / (xmax - xmin) * (x1 - x0),
                                y1 - (y - ymin) / (ymax - ymin) * (y1 - y0)) for x, y in values], np.int32)
            cv2.polylines(panel, [points], False, colour, 2, cv2.LINE_AA)
            for point in points:
                cv2.circle(panel, tuple(int(c) for c in point), 3, colour, -1, cv2.LINE_AA)
            cv2.putText(panel, key, (x0 + 6, margin + legend * number + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        colour, 1, cv2.LINE_AA)
        panels.append(panel)
    return np.hstack(panels)


def validation_error_picture(image: np.ndarray, disparity: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """ccnext-eval's error-map picture of one pair: (H,W,3) uint8 RGB, predicted and ground-truth
    disparity (H,W) px; depth in units of fx*baseline (1/disparity: AbsRel does not need the camera)."""
    from ccnext_core.evaluation.evaluate import error_map_picture
    from ccnext_core.evaluation.metrics import abs_rel_map

    with np.errstate(divide="ignore", invalid="ignore"):
        pred_depth = np.where(disparity > 0, 1.0 / disparity, np.nan).astype(np.float32)
        gt_depth = np.where(gt > 0, 1.0 / gt, np.nan).astype(np.float32)
    mask = np.isfinite(gt_depth) & np.isfinite(pred_depth)
    return error_map_picture(image, pred_depth, abs_rel_map(gt_depth, pred_depth, mask))


class TrainingReport:
    """The log, curves, pictures and optional TensorBoard events of one run (no-ops when disabled)."""

    def __init__(self, out_dir: Path, enabled: bool = True, pictures: bool = True) -> None:
        self.out_dir, self.enabled, self.pictures = Path(out_dir), enabled, pictures
        self.epochs: list[dict[str, float]] = []
        self._sums: dict[str, float] = {}
        self._count = 0
        self._log = open(self.out_dir / "train_log.jsonl", "a") if enabled else None   # noqa: SIM115
        if enabled:
            earlier = _read_log(self.out_dir / "train_log.jsonl")
            self.epochs = [r for r in earlier if r.get("event") == "epoch"]
        self._tensorboard = _tensorboard_writer(self.out_dir / "tensorboard") if enabled else None

    def log(self, record: dict[str, Any]) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")
            self._log.flush()

    def add_step(self, record: dict[str, float]) -> None:
        """Accumulate one step's loss terms into this epoch's training means."""
        for key in _STEP_TERMS:
            if key in record:
                self._sums[key] = self._sums.get(key, 0.0) + record[key]
        self._count += 1
        if self._tensorboard is not None:
            for key in _STEP_TERMS:
                if key in record:
                    self._tensorboard.add_scalar(f"step/{key}", record[key], record["step"])

    def end_epoch(self, summary: dict[str, float], kept: Any = None) -> None:
        """Log the epoch summary (with the training means), redraw the curves, write the picture."""
        if not self.enabled:
            return
        summary = {"event": "epoch", **summary,
                   **{f"train_{k}": v / max(self._count, 1) for k, v in self._sums.items()}}
        self._sums, self._count = {}, 0
        self.log(summary)
        self.epochs.append(summary)
        if self._tensorboard is not None:
            for key, value in summary.items():
                if key not in ("event", "epoch") and isinstance(value, float):
                    self._tensorboard.add_scalar(f"epoch/{key}", value, summary["epoch"])
            self._tensorboard.flush()
        if not self.pictures:
            return
        cv2.imwrite(str(self.out_dir / "train_curves.png"), draw_curves(self.epochs))
        if kept is not None:
            picture = validation_error_picture(kept.image, kept.disparity, kept.gt)
            cv2.imwrite(str(self.out_dir / f"val_error_epoch_{int(summary['epoch']):03d}.png"), picture)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tensorboard is not None:
            self._tensorboard.close()


def _read_log(path: Path) -> list[dict[str, Any]]:
    """Earlier records of a resumed run's log (lines that do not parse are skipped)."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records
