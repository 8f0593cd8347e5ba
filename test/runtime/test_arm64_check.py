"""The pieces of scripts/arm64_check.sh that run natively (no emulation): the shell script parses, the
check script's ROS-free SGBM depth equals DepthProcessor's (ccnext-bag process) on a sample bag, its
network checks pass here, and its comparison fails on outputs that differ."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from ccnext_core.bags.io import read_images

REPO = Path(__file__).resolve().parents[1].parent
SCRIPT = REPO / "scripts" / "arm64_check.sh"
COMPRESSED = REPO / "bags" / "synthetic_stereo_compressed"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"


def _check_module():
    spec = importlib.util.spec_from_file_location("arm64_check", REPO / "scripts" / "arm64_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shell_script_parses_and_keeps_its_cache_outside_the_repo():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    text = SCRIPT.read_text()
    assert "${XDG_CACHE_HOME:-$HOME/.cache}/ccnext_ros/arm64" in text
    assert "torch==2.10.0" in text  # the newest aarch64 CPU build on PyPI (later ones are CUDA builds)


def test_ros_free_sgbm_depth_equals_depth_processor(tmp_path):
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    check = _check_module()
    figures, depth = check.sgbm_bag_depth(COMPRESSED, PARAMS)
    summary = process_bag(COMPRESSED, tmp_path / "out", load_params_file(PARAMS),
                          outputs=OutputSelection(True, False, False), progress=False)
    processed = read_images(tmp_path / "out", "/stereo/depth")
    assert figures["pairs"] == summary.pairs == len(processed) == depth.shape[0] > 0
    expected = np.stack([processed[stamp] for stamp in sorted(processed)])
    assert np.allclose(depth, expected, rtol=0, atol=1e-6, equal_nan=True)
    assert figures["valid_pixels"] == int(np.isfinite(expected).sum()) > 0


def test_network_checks_pass_natively_and_auto_is_the_faithful_network():
    check = _check_module()
    figures, arrays = check.network_checks(repeats=1)
    # The fused fp32 copy is the faithful network to fp32 rounding on every CPU; auto is that copy where
    # the CPU has no native bf16, and the bf16 path (held to bf16's bound) where it has.
    assert figures["fp32_vs_faithful_sigma_max_abs"] <= check.SAME_MACHINE_ATOL
    auto_atol = check.BF16_SIGMA_ATOL if figures["auto_precision"] == "bf16" else check.SAME_MACHINE_ATOL
    assert figures["auto_vs_faithful_sigma_max_abs"] <= auto_atol
    assert not check.same_machine_failures({"network": figures, "sgbm": {"pairs": 1, "valid_pixels": 1}})
    assert figures["disparity_finite"]
    assert arrays["faithful_sigma"].shape == (1, 1, check.NET_H, check.NET_W)
    assert arrays["disparity_auto"].shape == (check.NET_H, check.NET_W)


def _result_folder(folder: Path, check, depth: np.ndarray, sigma: np.ndarray) -> Path:
    folder.mkdir()
    network = {"weights_sha256": "same", "auto_choice": "fp32 fused", "auto_vs_faithful_sigma_max_abs": 0.0,
               "auto_vs_fp32_disparity_max_abs": 0.0, "disparity_finite": True, "faithful_ms": 1.0,
               "auto_ms": 1.0, "backend_compute_ms": 1.0}
    sgbm = {"pairs": depth.shape[0], "valid_pixels": int(np.isfinite(depth).sum()), "depth_sum_m": 1.0,
            "sgbm_ms_per_pair": 1.0}
    result = {"machine": folder.name, "torch": "t", "capability": "c", "threads": 1, "network": network,
              "sgbm": sgbm, "check_s": 1.0}
    (folder / "result.json").write_text(json.dumps(result))
    np.savez(folder / "arrays.npz", depth=depth, faithful_sigma=sigma, auto_sigma=sigma,
             disparity_auto=sigma[0, 0])
    return folder


def test_compare_passes_equal_outputs_and_fails_differing_ones(tmp_path, capsys):
    check = _check_module()
    depth = np.random.default_rng(1).uniform(1, 50, (2, 8, 16)).astype(np.float32)
    depth[0, 0, :4] = np.nan
    sigma = np.full((1, 1, 8, 16), 0.5, np.float32)
    native = _result_folder(tmp_path / "x86_64", check, depth, sigma)
    same = _result_folder(tmp_path / "same", check, depth.copy(), sigma.copy())
    assert check.compare(native, same) == 0
    assert "arm64 check: ok" in capsys.readouterr().out

    moved = depth.copy()
    moved[1, 2, 3] = np.nan     # one pixel of 256 invalid on one side: above the 1e-3 share
    assert check.compare(native, _result_folder(tmp_path / "moved", check, moved, sigma)) == 1
    off = sigma + 2 * check.CROSS_ISA_ATOL
    assert check.compare(native, _result_folder(tmp_path / "off", check, depth, off)) == 1
    assert "error:" in capsys.readouterr().err


def test_compare_without_results_is_a_usage_error(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "arm64_check.py"), "compare",
                           str(tmp_path), str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 2 and "has no result.json" in done.stderr
    assert "Traceback" not in done.stderr

