#!/usr/bin/env python3
"""docs/depth_filters.png: KITTI 2015 000005 through the depth_node pipeline (sgbm, config/kitti.yaml):
depth without and with hole filling (fill_holes_max_px 64), and the depth/uncertainty map (sigma_z).

The figure is derived from KITTI (CC BY-NC-SA 3.0); the KITTI images themselves stay in ../shared.

    python scripts/render_filters_figure.py [--kitti DIR] [-o docs/depth_filters.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from depth_filter_data import KITTI_2015_000005, KITTI_PARAMS, REPO, kitti_frame, run_processor  # noqa: E402

SCALE = 0.5   # panels at half the KITTI size and LEVELS colours keep the PNG small
LEVELS = 40


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kitti", type=Path, default=KITTI_2015_000005)
    parser.add_argument("-o", "--out", type=Path, default=REPO / "docs" / "depth_filters.png")
    args = parser.parse_args(argv)

    from ccnext_core.bags.params_file import read_params_file
    from ccnext_core.evaluation.pictures import (
        colourise_inverse_depth,
        colourise_linear,
        depth_colour_bar,
        linear_colour_bar,
        title_strip,
    )
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import OutputSelection

    frame = kitti_frame(args.kitti)
    params = {**read_params_file(KITTI_PARAMS, "depth_node"), "backend": "sgbm", "weights": ""}
    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    [plain] = run_processor([frame], build_config(params), outputs)
    [filled] = run_processor([frame], build_config({**params, "fill_holes_max_px": 64}), outputs)
    h, w = frame.depth_gt.shape
    size = (round(w * SCALE), round(h * SCALE))

    def small(image: np.ndarray) -> np.ndarray:
        return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST)

    near, far = 3.0, 80.0

    def banded(depth: np.ndarray) -> np.ndarray:
        """Depth rounded to LEVELS steps of inverse depth between far and near (a smaller PNG)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip((1.0 / depth - 1.0 / far) / (1.0 / near - 1.0 / far), 0.0, 1.0)
            return 1.0 / (np.rint(t * LEVELS) / LEVELS * (1.0 / near - 1.0 / far) + 1.0 / far)
    width = size[0]
    density = [100 * np.isfinite(r["depth"]).mean() for r in (plain, filled)]
    sigma = filled["uncertainty"]
    log_sigma = np.rint(np.log10(np.where(sigma > 0, sigma, np.nan)) * LEVELS / 3.0) * 3.0 / LEVELS
    parts = [
        title_strip(width, "KITTI 2015 000005 left image (grey)"),
        cv2.cvtColor(small(cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY)) // 8 * 8, cv2.COLOR_GRAY2BGR),
        title_strip(width, f"depth, sgbm (config/kitti.yaml), no filling: {density[0]:.0f} % of pixels"),
        small(colourise_inverse_depth(banded(plain["depth"]), near, far)),
        title_strip(width, f"depth, fill_holes_max_px 64: {density[1]:.0f} % of pixels"),
        small(colourise_inverse_depth(banded(filled["depth"]), near, far)),
        depth_colour_bar(width, near, far),
        title_strip(width, "depth/uncertainty sigma_z (log scale), fill_holes_max_px 64"),
        small(colourise_linear(log_sigma, -2.0, 1.0, cv2.COLORMAP_MAGMA)),
        linear_colour_bar(width, -2.0, 1.0, cv2.COLORMAP_MAGMA, [-2.0, -1.0, 0.0, 1.0], "sigma_z",
                          lambda v: f"{10 ** v:g} m"),
        title_strip(width, "Images: KITTI (Geiger et al.), CC BY-NC-SA 3.0"),
    ]
    figure = np.concatenate(parts, axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{args.out}: {figure.shape[1]}x{figure.shape[0]}, {args.out.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
