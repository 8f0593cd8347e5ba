"""scripts/gpu_train.sh --smoke: the first-weights recipe end to end on the CPU (one step at 64x64)."""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_gpu_recipe_smoke_runs_end_to_end_on_the_cpu(tmp_path, shared_dir):
    from ccnext_core.model.checkpoint import load_model

    env = {**os.environ, "OUT": str(tmp_path / "out"), "OMP_NUM_THREADS": "2"}
    script = str(ROOT / "scripts" / "gpu_train.sh")
    run = subprocess.run(["bash", script, "--smoke", "--shared", str(shared_dir), "--work",
                          str(tmp_path / "work")],
                         capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "CCNeXt better than SGBM on every set and metric" in run.stdout
    out = tmp_path / "out"
    # What a device run can hand back: at most 8 files of <= 16 MiB, no subfolders.
    files = sorted(out.iterdir())
    assert len(files) <= 8 and all(f.is_file() and f.stat().st_size <= 16 * 2**20 for f in files)
    summary = json.loads((out / "eval_summary.json").read_text())
    assert summary["smoke"] is True and summary["steps"] == 1
    assert set(summary["sets"]) == {"kitti2015_000005", "flyingthings3d"}
    for result in summary["sets"].values():
        assert set(result["mean"]) == {"ccnext", "sgbm"} and result["mean"]["sgbm"]["epe"] > 0
    assert (out / "train_log.jsonl").is_file() and (out / "train_curves.png").is_file()
    joined = tmp_path / "model_single_fp16.pt"
    joined.write_bytes(b"".join((out / name).read_bytes() for name in summary["weights_parts"]))
    model = load_model(joined)
    assert model.config.decoder == "single"
    assert model.provenance["trained"].startswith("NOT TRAINED") and model.provenance["stored_as"] == "fp16"
    assert set(model.provenance["eval"]) == {"kitti2015_000005", "flyingthings3d"}


def test_recipe_refuses_to_run_without_a_gpu_unless_smoke(tmp_path, capsys):
    from ccnext_core.training.first_weights import main

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    assert main(["--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.startswith("error: no CUDA device")
    assert main(["--out", str(tmp_path / "o"), "--shared", str(tmp_path / "nowhere")]) == 2
    assert "no data/ folder" in capsys.readouterr().err
