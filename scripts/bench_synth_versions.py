"""Side-by-side rendering rate of the synthetic renderer at two git revisions, in one process.

Loads ``ccnext_core/scenes/flyingthings.py`` as it was at ``--base`` (default: main) next to the working
tree's, and renders the same pairs with both, interleaved pair by pair, numpy / OpenCV on one thread.
Prints, per version, pairs per CPU second over the best of ``--repeats`` per pair (the least disturbed
by other processes), the ratio, the CPU model and the load average. Run with OMP_NUM_THREADS=1.
"""

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import cv2

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def load(path: Path, name: str) -> types.ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module        # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="git revision to compare against (default main)")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--textures", nargs="*", default=[], help="photo folders (default procedural)")
    args = parser.parse_args()
    try:
        source = f"{args.base}:ccnext_core/scenes/flyingthings.py"
        old_source = subprocess.run(["git", "show", source], cwd=ROOT,
                                    check=True, capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as err:
        print(f"error: cannot read the renderer at {args.base}: {err.stderr.strip()}", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as folder:
        old_path = Path(folder) / "synth_base.py"
        old_path.write_text(old_source)
        versions = {args.base: load(old_path, "synth_base"),
                    "working tree": load(ROOT / "ccnext_core" / "scenes" / "flyingthings.py", "synth_now")}
    atlases = {name: module.build_atlas(module.SynthConfig(), 0, module.TextureSource(args.textures))
               for name, module in versions.items()}
    best = {k: [float("inf")] * args.pairs for k in versions}
    for _ in range(args.repeats):
        for index in range(args.pairs):
            for name, module in versions.items():
                started = time.process_time()
                module.render_pair(module.SynthConfig(), 0, index, atlases[name])
                best[name][index] = min(best[name][index], time.process_time() - started)
    cpu = read_cpuinfo()[0]
    for name in versions:
        print(f"{name}: {args.pairs / sum(best[name]):.1f} pairs per CPU second (640x192, best of "
              f"{args.repeats} per pair, {args.pairs} pairs)")
    print(f"ratio {sum(best[args.base]) / sum(best['working tree']):.2f}x; CPU {cpu}; "
          f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
