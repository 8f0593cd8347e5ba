"""The paper's statistics over per-image results: medians, Shapiro-Wilk normality, and a paired
Wilcoxon signed-rank comparison of two methods with Bonferroni correction (scipy)."""

from __future__ import annotations

import csv
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from ccnext_core.cli import printable
from ccnext_core.paths import kind_of

IMAGE_COLUMN = "image"


def read_results(path: str | Path) -> dict[str, dict[str, float]]:
    """Per-image metrics CSV (column ``image`` + numeric metric columns) -> {image: {metric: value}}."""
    try:
        kind = os.stat(path).st_mode
        if not stat.S_ISREG(kind):   # a FIFO would block, /dev/zero fill the memory
            raise ValueError(f"results file {path} is {kind_of(kind)}, not a CSV file")
        with open(path, newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as err:
        raise ValueError(f"cannot read results file {path}: {err.strerror}") from err
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"results file {path} is not a UTF-8 CSV file: {err}") from err
    if not rows or IMAGE_COLUMN not in rows[0]:
        raise ValueError(f"{path} has no '{IMAGE_COLUMN}' column or no rows")
    results = {}
    for row in rows:
        values = {}
        for key, text in row.items():
            if key == IMAGE_COLUMN:
                continue
            try:
                values[key] = float(text)
            except (TypeError, ValueError):
                continue
        results[row[IMAGE_COLUMN]] = values
    return results


@dataclass(frozen=True)
class Comparison:
    """One metric of two methods on the same images."""

    metric: str
    n: int
    median_a: float
    median_b: float
    shapiro_p_a: float
    shapiro_p_b: float
    wilcoxon_p: float
    corrected_p: float          # Bonferroni: wilcoxon_p x number of metrics compared, at most 1
    significant: bool           # corrected_p < alpha


def _shapiro(values: np.ndarray) -> float:
    """Shapiro-Wilk p of ``values``; NaN (no test) for fewer than 3 values or a constant sample (e.g.
    a density of 1.0 on every image), whose shape the test cannot judge: scipy warned "Input data has
    range zero" there and returned a meaningless p = 1."""
    if values.size < 3 or np.ptp(values) == 0:
        return float("nan")
    return float(stats.shapiro(values).pvalue)


def compare(
    a: dict[str, dict[str, float]],
    b: dict[str, dict[str, float]],
    metrics: list[str] | None = None,
    alpha: float = 0.05,
) -> list[Comparison]:
    """Paired comparison of two result sets on the images they share, one row per metric."""
    images = sorted(set(a) & set(b))
    if len(images) < 2:
        raise ValueError(f"the two result files share {len(images)} image(s); need at least 2")
    if metrics is None:
        metrics = [m for m in a[images[0]] if m in b[images[0]]]
    rows = []
    for metric in metrics:
        pairs = np.array([(a[i].get(metric, math.nan), b[i].get(metric, math.nan)) for i in images])
        pairs = pairs[np.isfinite(pairs).all(axis=1)]
        if len(pairs) < 2:
            continue
        diff = pairs[:, 0] - pairs[:, 1]
        p = float(stats.wilcoxon(pairs[:, 0], pairs[:, 1]).pvalue) if np.any(diff != 0) else 1.0
        rows.append((metric, pairs, p))
    if not rows:   # an empty table with exit 0 read as "no difference"
        asked = printable(", ".join(metrics)) if metrics else "no column in common"
        raise ValueError(f"no metric has finite values in both result files on at least 2 of their "
                         f"{len(images)} shared images ({asked})")
    comparisons = []
    for metric, pairs, p in rows:
        corrected = min(1.0, p * len(rows))
        comparisons.append(Comparison(
            metric, len(pairs), float(np.median(pairs[:, 0])), float(np.median(pairs[:, 1])),
            _shapiro(pairs[:, 0]), _shapiro(pairs[:, 1]), p, corrected, corrected < alpha))
    return comparisons


def _p(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.3g}"


def format_comparison(comparisons: list[Comparison], name_a: str = "A", name_b: str = "B") -> str:
    """A fixed-width table of :func:`compare` results: every column as wide as its widest cell
    (a metric name such as disparity_density, long file names), so the header stays above its
    values; "n/a" where a test was not run (see ``_shapiro``)."""
    wm = max([len("metric")] + [len(c.metric) for c in comparisons])
    wa, wb = max(14, len(name_a) + 7), max(14, len(name_b) + 7)
    lines = [f"{'metric':<{wm}} {'n':>5} {'median ' + name_a:>{wa}} {'median ' + name_b:>{wb}} "
             f"{'shapiro A':>10} {'shapiro B':>10} {'wilcoxon':>10} {'bonferroni':>10}"]
    for c in comparisons:
        mark = " *" if c.significant else ""
        lines.append(f"{c.metric:<{wm}} {c.n:>5} {c.median_a:>{wa}.4f} {c.median_b:>{wb}.4f} "
                     f"{_p(c.shapiro_p_a):>10} {_p(c.shapiro_p_b):>10} {_p(c.wilcoxon_p):>10} "
                     f"{_p(c.corrected_p):>10}{mark}")
    return "\n".join(lines)
