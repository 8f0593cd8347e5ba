"""Readable figures with OpenCV drawing only: title strips, labelled colour bars, legends, hatching.

Every label sits on its own black strip (never over image content), inside the picture with a
margin, and labels of one colour bar never overlap (a tick label that would collide is left out;
the two end labels always stay). Images are BGR uint8, as cv2.imwrite takes them.

Depth pictures colour *inverse* depth (1/z, turbo: near = red, far = blue), which spreads the near
range where stereo is accurate; the colour bar says so and is labelled in metres.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.42
TEXT_COLOUR = (255, 255, 255)
MARGIN = 4                       # px kept free at the picture edges
LABEL_GAP = 10                   # px between two labels of one colour bar
TITLE_HEIGHT = 20
BAR_HEIGHT = 14
TICK_HEIGHT = 4
COLOUR_BAR_HEIGHT = TITLE_HEIGHT + BAR_HEIGHT + TICK_HEIGHT + TITLE_HEIGHT   # caption, bar, ticks, labels
LEGEND_LINE_HEIGHT = 20
SWATCH = 14
INVALID_BGR = (150, 150, 150)                    # no value (no match, outside the depth limits)
HATCH_BGR = ((70, 70, 70), (20, 20, 20))         # area the method cannot cover (search margin, crop)
MISSING_BGR = (255, 0, 255)                      # ground truth exists but no prediction
NO_DATA_BGR = (0, 0, 0)                          # no ground truth
LegendEntry = tuple[str, tuple | str]            # (text, BGR colour or "hatch")


def text_width(text: str) -> int:
    return cv2.getTextSize(text, FONT, FONT_SCALE, 1)[0][0]


def _put(image: np.ndarray, text: str, x: int, baseline_y: int) -> None:
    cv2.putText(image, text, (int(x), int(baseline_y)), FONT, FONT_SCALE, TEXT_COLOUR, 1, cv2.LINE_AA)


def fit_text(text: str, width: int) -> str:
    """`text`, shortened with '...' until it fits `width` minus the margins."""
    if text_width(text) <= width - 2 * MARGIN:
        return text
    while text and text_width(text + "...") > width - 2 * MARGIN:
        text = text[:-1]
    return text + "..."


def title_strip(width: int, text: str) -> np.ndarray:
    """(TITLE_HEIGHT, width, 3) black strip with `text` left-aligned inside the margin."""
    strip = np.zeros((TITLE_HEIGHT, width, 3), np.uint8)
    _put(strip, fit_text(text, width), MARGIN, TITLE_HEIGHT - 6)
    return strip


def hatch(image: np.ndarray, mask: np.ndarray, colours: tuple = HATCH_BGR, period: int = 8) -> np.ndarray:
    """`image` with diagonal stripes of two colours where `mask` (H, W) is True (in place, returned)."""
    v, u = np.indices(mask.shape)
    stripes = ((u + v) // (period // 2)) % 2 == 0
    image[mask & stripes] = colours[0]
    image[mask & ~stripes] = colours[1]
    return image


def colourise_inverse_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) BGR turbo on 1/z between near (red) and far (blue); NaN -> INVALID_BGR."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = (1.0 / np.nan_to_num(depth, nan=far) - 1.0 / far) / (1.0 / near - 1.0 / far)
    image = cv2.applyColorMap(np.rint(255 * np.clip(inverse, 0, 1)).astype(np.uint8), cv2.COLORMAP_TURBO)
    image[~np.isfinite(depth)] = INVALID_BGR
    return image


def colourise_linear(values: np.ndarray, vmin: float, vmax: float, colormap: int) -> np.ndarray:
    """(H, W) -> (H, W, 3) BGR through a cv2 colormap, clipped to [vmin, vmax]; NaN -> NO_DATA_BGR."""
    scaled = np.clip((np.nan_to_num(values, nan=vmin) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    image = cv2.applyColorMap(np.rint(255 * scaled).astype(np.uint8), colormap)
    image[~np.isfinite(values)] = NO_DATA_BGR
    return image


def depth_limits(depth: np.ndarray, fallback: tuple[float, float] = (1.0, 100.0),
                 min_depth: float | None = None, max_depth: float | None = None) -> tuple[float, float]:
    """(near, far) of the depth colour scale (demo, ccnext-eval, the node's depth/color topic):
    the 2nd and 98th percentiles of the finite depths (metres), clipped to [min_depth, max_depth]
    where given; far > near. `fallback` (clipped too) when no depth is valid."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size:
        near, far = (float(v) for v in np.percentile(valid, [2.0, 98.0]))
    else:
        near, far = fallback
    low = min_depth if min_depth is not None else -np.inf
    high = max_depth if max_depth is not None else np.inf
    near, far = float(np.clip(near, low, high)), float(np.clip(far, low, high))
    return near, max(far, near * 1.01)


def depth_colour_rgb(depth: np.ndarray, min_depth: float | None = None,
                     max_depth: float | None = None) -> np.ndarray:
    """(H, W) metres (NaN invalid) -> (H, W, 3) uint8 RGB on the demo's scale: turbo on inverse depth
    between `depth_limits` (near = red), invalid pixels INVALID_BGR grey."""
    near, far = depth_limits(depth, min_depth=min_depth, max_depth=max_depth)
    return cv2.cvtColor(colourise_inverse_depth(depth, near, far), cv2.COLOR_BGR2RGB)


def nice_depth_ticks(near: float, far: float) -> list[float]:
    """Round depths (1, 2, 5 x 10^k m) strictly between near and far."""
    ticks = []
    for exponent in range(-2, 5):
        for mantissa in (1, 2, 5):
            value = mantissa * 10.0 ** exponent
            if near < value < far:
                ticks.append(value)
    return ticks


def _format_metres(value: float) -> str:
    return f"{value:.0f} m" if value >= 10 or value == round(value) else f"{value:.1f} m"


def _place_labels(width: int, positions: Sequence[float], labels: Sequence[str]) -> list[tuple[int, str]]:
    """(x, text) of the labels that fit: ends first, then the rest where they collide with none."""
    order = [0, len(labels) - 1] + list(range(1, len(labels) - 1)) if len(labels) > 1 else [0]
    placed: list[tuple[int, int, str]] = []
    for i in order:
        w = text_width(labels[i])
        x = int(round(np.clip(positions[i] - w / 2, MARGIN, width - MARGIN - w)))
        if all(x + w + LABEL_GAP <= other_x or other_x + other_w + LABEL_GAP <= x
               for other_x, other_w, _ in placed):
            placed.append((x, w, labels[i]))
    return sorted((x, text) for x, _, text in placed)


def colour_bar(width: int, caption: str, colours: np.ndarray, positions: Sequence[float],
               labels: Sequence[str]) -> np.ndarray:
    """(COLOUR_BAR_HEIGHT, width, 3): caption, the (width, 3) BGR `colours` row, ticks, labels.

    positions: x px of each label's tick along the bar (ticks whose label does not fit are still drawn).
    """
    block = np.zeros((COLOUR_BAR_HEIGHT, width, 3), np.uint8)
    _put(block, fit_text(caption, width), MARGIN, TITLE_HEIGHT - 6)
    top = TITLE_HEIGHT
    block[top:top + BAR_HEIGHT, MARGIN:width - MARGIN] = colours[None, MARGIN:width - MARGIN]
    for x in positions:
        x = int(np.clip(round(x), MARGIN, width - MARGIN - 1))
        block[top + BAR_HEIGHT:top + BAR_HEIGHT + TICK_HEIGHT, x] = TEXT_COLOUR
    for x, text in _place_labels(width, positions, labels):
        _put(block, text, x, COLOUR_BAR_HEIGHT - 5)
    return block


def _bar_columns(width: int) -> np.ndarray:
    """Bar parameter t in [0, 1] for every column (0 at the left margin, 1 at the right one)."""
    return np.clip((np.arange(width) - MARGIN) / max(width - 2 * MARGIN - 1, 1), 0.0, 1.0)


def depth_colour_bar(width: int, near: float, far: float, caption: str | None = None) -> np.ndarray:
    """Colour bar of `colourise_inverse_depth`, far (left) to near (right), labelled in metres."""
    t = _bar_columns(width)
    inverse = 1.0 / far + t * (1.0 / near - 1.0 / far)
    colours = colourise_inverse_depth((1.0 / inverse)[None, :], near, far)[0]
    values = [far, *sorted(nice_depth_ticks(near, far), reverse=True), near]

    def x_of(depth: float) -> float:
        return MARGIN + (1.0 / depth - 1.0 / far) / (1.0 / near - 1.0 / far) * (width - 2 * MARGIN - 1)

    caption = caption or (f"depth in metres, {near:.1f} - {far:.1f} m; colour scale linear in inverse "
                          "depth 1/z (near = red)")
    labels = [f"{far:.1f} m", *(_format_metres(v) for v in values[1:-1]), f"{near:.1f} m"]
    return colour_bar(width, caption, colours, [x_of(v) for v in values], labels)


def linear_colour_bar(width: int, vmin: float, vmax: float, colormap: int, ticks: Sequence[float],
                      caption: str, fmt: Callable[[float], str] = "{:g}".format) -> np.ndarray:
    """Colour bar of `colourise_linear` from vmin (left) to vmax (right) with labels at `ticks`."""
    t = _bar_columns(width)
    colours = colourise_linear((vmin + t * (vmax - vmin))[None, :], vmin, vmax, colormap)[0]
    positions = [MARGIN + (v - vmin) / (vmax - vmin) * (width - 2 * MARGIN - 1) for v in ticks]
    return colour_bar(width, caption, colours, positions, [fmt(v) for v in ticks])


def _legend_lines(width: int, texts: Sequence[str]) -> list[list[int]]:
    """Indices of the entries on each legend line (as many per line as fit)."""
    lines: list[list[int]] = [[]]
    used = MARGIN
    for i, text in enumerate(texts):
        w = SWATCH + 6 + text_width(text) + 16
        if lines[-1] and used + w > width - MARGIN:
            lines.append([])
            used = MARGIN
        lines[-1].append(i)
        used += w
    return lines


def legend(width: int, entries: Sequence[LegendEntry]) -> np.ndarray:
    """Legend strip: (text, BGR colour or "hatch") entries, wrapped onto as many lines as needed."""
    texts = [fit_text(text, width - SWATCH - 6) for text, _ in entries]
    lines = _legend_lines(width, texts)
    strip = np.zeros((LEGEND_LINE_HEIGHT * len(lines), width, 3), np.uint8)
    for row, indices in enumerate(lines):
        x, top = MARGIN, row * LEGEND_LINE_HEIGHT + (LEGEND_LINE_HEIGHT - SWATCH) // 2
        for i in indices:
            swatch = strip[top:top + SWATCH, x:x + SWATCH]
            if entries[i][1] == "hatch":
                hatch(swatch, np.ones(swatch.shape[:2], bool), period=6)
            else:
                swatch[:] = entries[i][1]
            cv2.rectangle(strip, (x, top), (x + SWATCH - 1, top + SWATCH - 1), (200, 200, 200), 1)
            _put(strip, texts[i], x + SWATCH + 6, top + SWATCH - 3)
            x += SWATCH + 6 + text_width(texts[i]) + 16
    return strip


def depth_panel(depth: np.ndarray, near: float, far: float,
                invalid_text: str = "no depth: no match, or outside min/max_depth",
                ) -> tuple[np.ndarray, list[LegendEntry]]:
    """(BGR depth picture, its legend entries): invalid pixels grey (`invalid_text` in the legend),
    the matcher's unsearched left margin (columns without any depth, e.g. sgbm's search range) hatched."""
    panel = colourise_inverse_depth(depth, near, far)
    margin = leading_empty_columns(depth)
    margin_mask = np.zeros(depth.shape, bool)
    margin_mask[:, :margin] = True
    hatch(panel, margin_mask)
    entries: list[LegendEntry] = [(invalid_text, INVALID_BGR)]
    if margin:
        entries.append((f"not searched: the matcher's left margin ({margin} px)", "hatch"))
    return panel, entries


def leading_empty_columns(values: np.ndarray) -> int:
    """How many columns from the left hold no finite value at all (e.g. sgbm's unsearched margin)."""
    empty = ~np.isfinite(values).any(axis=0)
    return int(np.argmin(empty)) if not empty.all() else values.shape[1]


def side_by_side_frame(left_bgr: np.ndarray, depth: np.ndarray, near: float, far: float,
                       left_title: str, depth_title: str, legend_lines: int = 0) -> np.ndarray:
    """One video frame: the left image beside its depth on the fixed scale [near, far] (metres).

    left_bgr: (H, W, 3) uint8 BGR; depth: (H, W) metres, NaN invalid (grey, as in the demo's picture:
    `depth_panel`). Below both: the colour bar (`depth_colour_bar`) and the legend (`legend`), each
    2 W wide. The legend is padded to `legend_lines` lines, so that every frame of a video has the
    same size: (TITLE_HEIGHT + H + COLOUR_BAR_HEIGHT + LEGEND_LINE_HEIGHT x lines, 2 W, 3) BGR uint8.
    """
    height, width = depth.shape
    panel, entries = depth_panel(depth, near, far)
    strip = legend(2 * width, entries)
    lines = max(legend_lines, strip.shape[0] // LEGEND_LINE_HEIGHT)
    if strip.shape[0] < lines * LEGEND_LINE_HEIGHT:
        strip = np.vstack([strip, np.zeros((lines * LEGEND_LINE_HEIGHT - strip.shape[0], 2 * width, 3),
                                           np.uint8)])
    return np.vstack([
        np.hstack([title_strip(width, left_title), title_strip(width, depth_title)]),
        np.hstack([left_bgr, panel]),
        depth_colour_bar(2 * width, near, far),
        strip,
    ])


def side_by_side_legend_lines(width: int) -> int:
    """Legend lines of `side_by_side_frame` for a (., width) depth with every entry it can show (the
    invalid grey and the hatched margin, at its widest): the height every frame is padded to."""
    _, entries = depth_panel(np.full((1, width), np.nan), 1.0, 2.0)   # all empty: margin = width px
    return len(_legend_lines(2 * width, [fit_text(text, 2 * width - SWATCH - 6) for text, _ in entries]))
