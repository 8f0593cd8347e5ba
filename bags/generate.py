"""Regenerate the sample bags in this folder from the seeded synthetic scene (ccnext_core.scenes.sample).

    python bags/generate.py            # writes every bag in SAMPLES (bags/synthetic_stereo/, ...)
    python bags/generate.py synthetic_kitti_bare.mcap    # only that one

Existing outputs are replaced. Rendering takes about a minute on one core. A new sample bag is one
more ``SAMPLES`` entry: output name, a writer ``(path, config) -> frame count``, the scene config.
"""

import argparse
import shutil
import sys
from functools import partial
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # runs from a plain checkout too, not only after `pip install -e .`

from ccnext_core.scenes.sample import SceneConfig, write_bare_mcap, write_sample_bag  # noqa: E402

SAMPLE_CONFIG = SceneConfig()
BARE_CONFIG = SceneConfig(frames=8)
SAMPLES = {
    "synthetic_stereo": (write_sample_bag, SAMPLE_CONFIG),
    "synthetic_kitti_bare.mcap": (write_bare_mcap, BARE_CONFIG),
    # the first 6 frames of synthetic_stereo, images as lossless png CompressedImage
    "synthetic_stereo_compressed": (partial(write_sample_bag, image_codec="png"), SceneConfig(frames=6)),
}


def _size_mb(path: Path) -> float:
    files = path.iterdir() if path.is_dir() else [path]
    return sum(f.stat().st_size for f in files) / 1e6


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"bags to write (default: all of {', '.join(SAMPLES)})")
    parser.add_argument("--out-dir", type=Path, default=HERE, help="where to write (default: bags/)")
    args = parser.parse_args(argv)
    unknown = [name for name in args.names if name not in SAMPLES]
    if unknown:
        parser.error(f"unknown sample bag {', '.join(unknown)} (known: {', '.join(SAMPLES)})")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for name in args.names or SAMPLES:
        write, config = SAMPLES[name]
        out = args.out_dir / name
        if out.is_dir():
            shutil.rmtree(out)
        out.unlink(missing_ok=True)
        frames = write(out, config)
        print(f"{out}: {frames} frames, {_size_mb(out):.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
