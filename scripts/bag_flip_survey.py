#!/usr/bin/env python3
"""Survey: what single-byte flips in a bag do to the stereo pairs read from it (issue 11's measure).

    .venv/bin/python scripts/bag_flip_survey.py [BAG] [--flips N] [--seed S]

Flips one random bit of one random byte of the bag's storage file, N times (each on a fresh copy),
reads the stereo pairs (``iter_stereo_frames``: decoded left/right images, CameraInfos, ground
truth) and compares them with the undamaged bag's. Prints how many flips were reported (any
``damage_found``), how many gave pairs equal to the undamaged ones, how many silently differ (a
different pair without reported damage: must be 0) and the mean share of pairs that survived
(present and bit-identical). Pairs equal at the input mean equal depth: the pipeline is deterministic.
"""

from __future__ import annotations

import argparse
import random
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ccnext_core.bags.io import BagReader, BagStereoFrame, iter_stereo_frames  # noqa: E402
from ccnext_core.errors import BagError  # noqa: E402


def _key(frame: BagStereoFrame) -> tuple:
    depth = b"" if frame.depth is None else frame.depth.tobytes()
    infos = tuple(np.concatenate([i.k.ravel(), i.p.ravel()]).tobytes()
                  for i in (frame.left_info, frame.right_info))
    return frame.stamp_ns, frame.left.tobytes(), frame.right.tobytes(), depth, infos


def read_pairs(bag: Path) -> tuple[list[tuple], list[str]]:
    """(pair keys, descriptions of the damage found); a BagError counts as reported, no pair."""
    try:
        with BagReader(bag) as reader:
            pairs = [_key(f) for f in iter_stereo_frames(reader)]
            return pairs, [d.describe() for d in reader.damage_found]
    except BagError as err:
        return [], [f"error: {err}"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", nargs="?", type=Path, default=REPO / "bags" / "synthetic_stereo")
    parser.add_argument("--flips", type=int, default=100)
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args(argv)
    storage = args.bag if args.bag.is_file() else next(
        p for p in sorted(args.bag.iterdir()) if p.suffix in (".mcap", ".db3"))
    clean, damage = read_pairs(args.bag)
    if damage or not clean:
        print(f"error: {args.bag}: the undamaged bag must read clean ({damage})", file=sys.stderr)
        return 1
    data = storage.read_bytes()
    rng = random.Random(args.seed)
    reported = equal = silent = 0
    survived = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in range(args.flips):
            offset, bit = rng.randrange(len(data)), rng.randrange(8)
            copy = Path(tmp) / f"flip{n}"
            if args.bag.is_dir():
                shutil.copytree(args.bag, copy)
                target = copy / storage.name
            else:
                copy.mkdir()
                target = copy / storage.name
            damaged = bytearray(data)
            damaged[offset] ^= 1 << bit
            target.write_bytes(bytes(damaged))
            pairs, found = read_pairs(copy if args.bag.is_dir() else target)
            shutil.rmtree(copy)
            same = pairs == clean
            reported += bool(found)
            equal += same
            silent += (not found) and not same
            survived.append(len(set(pairs) & set(clean)) / len(clean))
            print(f"flip {n:3d} at byte {offset:>9d} bit {bit}: {len(pairs):2d}/{len(clean)} pairs, "
                  f"{'equal' if same else 'differ'}, "
                  f"{found[0] if found else 'no damage'}")
    print(f"\n{args.bag}: {args.flips} single-bit flips (seed {args.seed})")
    print(f"  reported damage:           {reported}")
    print(f"  pairs equal to undamaged:  {equal}")
    print(f"  silently different:        {silent}")
    print(f"  mean share of pairs kept:  {100 * sum(survived) / len(survived):.1f} %")
    return 1 if silent else 0


if __name__ == "__main__":
    sys.exit(main())
