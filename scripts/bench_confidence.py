#!/usr/bin/env python3
"""Cost of the confidence output: DepthProcessor time per pair without and with `confidence`
(confidence_method lr_check: a second, mirrored backend pass), measured side by side, alternating,
on one frame of the generated street scene. Prints the medians, their ratio, the CPU and the load.

    python scripts/bench_confidence.py                       # sgbm, the sample bag's params file
    python scripts/bench_confidence.py --params-file config/kitti.yaml --pairs 20
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--params-file", default=str(REPO / "bags" / "synthetic_stereo.params.yaml"))
    parser.add_argument("--pairs", type=int, default=12, help="pairs per variant (default 12)")
    args = parser.parse_args(argv)

    from ccnext_core.scenes.sample import SceneConfig, camera_infos, render_frame
    from ccnext_ros.conversions import array_to_image, camera_info_data_to_msg, ns_to_stamp
    from ccnext_ros.params import ParameterError, load_params_file
    from ccnext_ros.processor import DepthProcessor, OutputSelection

    try:
        config = load_params_file(args.params_file)
    except ParameterError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    scene = SceneConfig()
    frame = render_frame(scene, 5)
    infos = camera_infos(scene)
    processor = DepthProcessor(config)
    times: dict[bool, list[float]] = {False: [], True: []}
    stamp = 10**9
    for _ in range(args.pairs):
        for confidence in (False, True):
            stamp += 10**8
            messages = {}
            for side, info, rgb in (("left", infos[0], frame.left), ("right", infos[1], frame.right)):
                image = array_to_image(rgb, "rgb8")
                image.header.stamp = ns_to_stamp(stamp)
                info_msg = camera_info_data_to_msg(info)
                info_msg.header.stamp = image.header.stamp
                processor.add_info(side, info_msg)
                messages[side] = image
            processor.add_image("left", messages["left"], 1)
            pair = processor.add_image("right", messages["right"], 2)
            start = time.perf_counter()
            processor.process(pair, OutputSelection(confidence=confidence))
            times[confidence].append(time.perf_counter() - start)
    plain, with_confidence = (statistics.median(times[flag]) for flag in (False, True))
    print(f"backend {processor.backend.name}, {scene.width}x{scene.height}, {args.pairs} pairs each")
    print(f"median per pair: {1e3 * plain:.0f} ms without confidence, {1e3 * with_confidence:.0f} ms with "
          f"lr_check confidence, ratio {with_confidence / plain:.2f}")
    print(f"CPU: {read_cpuinfo()[0]}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
