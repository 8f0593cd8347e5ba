"""Regenerate the sample bags in this folder from the seeded synthetic scene (ccnext_core.synthetic).

    python bags/generate.py   # synthetic_stereo/, synthetic_stereo_compressed/, synthetic_kitti_bare.mcap

Existing outputs are replaced. Rendering takes about a minute on one core.
"""

import argparse
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # runs from a plain checkout too, not only after `pip install -e .`

from ccnext_core.synthetic import SceneConfig, write_bare_mcap, write_sample_bag  # noqa: E402

SAMPLE_BAG = "synthetic_stereo"
BARE_MCAP = "synthetic_kitti_bare.mcap"
COMPRESSED_BAG = "synthetic_stereo_compressed"
SAMPLE_CONFIG = SceneConfig()
BARE_CONFIG = SceneConfig(frames=8)
COMPRESSED_CONFIG = SceneConfig(frames=6)  # the first 6 frames of the sample, png (lossless) CompressedImage
COMPRESSED_CODEC = "png"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=HERE, help="where to write (default: bags/)")
    args = parser.parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    bag, bare = args.out_dir / SAMPLE_BAG, args.out_dir / BARE_MCAP
    compressed = args.out_dir / COMPRESSED_BAG
    for folder in (bag, compressed):
        shutil.rmtree(folder, ignore_errors=True)
    bare.unlink(missing_ok=True)
    for folder, config, codec in ((bag, SAMPLE_CONFIG, None),
                                  (compressed, COMPRESSED_CONFIG, COMPRESSED_CODEC)):
        frames = write_sample_bag(folder, config, image_codec=codec)
        print(f"{folder}: {frames} frames, {sum(f.stat().st_size for f in folder.iterdir()) / 1e6:.1f} MB")
    frames = write_bare_mcap(bare, BARE_CONFIG)
    print(f"{bare}: {frames} frames, {bare.stat().st_size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
