"""ccnext-train's last line says when its weights are a smoke run, not a model, and what a real run needs
(issue 26); the README says it where the training command stands."""

import json
from pathlib import Path

from ccnext_core.training.train import SMOKE_PAIRS, main, pairs_trained, smoke_note

REPO = Path(__file__).resolve().parents[2]


def test_a_small_run_ends_with_the_smoke_weights_line(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["--dataset", "synthetic", "--pairs", "2", "--size", "64x64", "--batch-size", "1",
                 "--epochs", "1", "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2] == f"single-view checkpoint for the node: {out / 'model_single.pt'}"
    note = "note: smoke weights, not a depth model: 2 training pairs at 64x64"
    assert lines[-1].startswith(note), lines[-1]
    assert "AbsRel ~0.9" in lines[-1] and "GPU" in lines[-1] and "scripts/gpu_train.sh" in lines[-1]


def test_pairs_are_counted_over_resumed_runs_and_a_real_run_gets_no_note(tmp_path):
    log = [{"event": "start", "global_batch": 8}, {"epoch": 1, "step": 10}, {"event": "epoch", "epoch": 1},
           {"event": "start", "global_batch": 8, "resumed_from_step": 10}, {"epoch": 2, "step": 25}]
    (tmp_path / "train_log.jsonl").write_text("\n".join(json.dumps(r) for r in log) + "\n{truncated")
    assert pairs_trained(tmp_path) == 200
    assert pairs_trained(tmp_path / "missing") == 0
    assert smoke_note(SMOKE_PAIRS - 1, 1280, 384) is not None
    assert smoke_note(SMOKE_PAIRS, 1280, 384) is None


def test_the_readme_says_the_training_command_gives_smoke_weights():
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Training and evaluation")[1].split("\n## ")[0]
    assert "ccnext-train --dataset bag --data bags/synthetic_stereo" in section
    assert all(word in section for word in ("smoke", "AbsRel", "scripts/gpu_train.sh", "GPU"))
