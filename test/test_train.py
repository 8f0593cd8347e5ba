"""Self-supervised training: learning on a synthetic sequence, the CLI loop train -> eval -> load,
resume, bf16, and the dual -> single export.

Run as a script for the documented overfit run (more steps, prints the figures):
    python test/test_train.py --steps 300
"""

import argparse
import json
import math
import sys
import time

import numpy as np
import pytest
import torch

from ccnext_core.train import (
    TrainConfig,
    build_model,
    compute_loss,
    first_view_disparity,
    main,
    step_generator,
    train,
)


def synthetic_sequence(width=128, height=64, frames=2):
    """First frames of H4's synthetic street at a small size: tensors and ground-truth disparity."""
    from ccnext_core import synthetic

    fx = 360.77 * width / 640
    config = synthetic.SceneConfig(width=width, height=height, fx=fx, fy=fx, cx=width / 2 - 0.5,
                                   cy=height / 2 - 0.5, frames=frames, supersample=1)
    rendered = list(synthetic.render_sequence(config))

    def stack(images):
        return torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255 for i in images])

    gt = torch.stack([torch.from_numpy(fx * config.baseline / f.depth) for f in rendered])[:, None]
    return stack([f.left for f in rendered]), stack([f.right for f in rendered]), gt


@torch.no_grad()
def measure(model, left, right, gt, config):
    direction = torch.ones(left.shape[0])
    loss = compute_loss(model, left, right, direction, config, tie_break_std=0.0)
    disparity = first_view_disparity(model, left, right, config)
    return float(loss.photometric), float((disparity - gt).abs().mean())


def overfit(steps, width=128, height=64, frames=2, batch_size=1, learning_rate=2e-4, seed=0, report=None,
            per_scale=None):
    """Train on a few synthetic frames without augmentation; returns (initial, final) (photometric, EPE).

    EPE is that of the first view's scale-0 disparity (what the node uses); ``per_scale(model, data)``
    is called at the end when given."""
    left, right, gt = synthetic_sequence(width, height, frames)
    config = TrainConfig(width=width, height=height, batch_size=batch_size, learning_rate=learning_rate,
                         augmentation=False, seed=seed)
    torch.manual_seed(seed)
    model = build_model(config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
    initial = measure(model, left, right, gt, config)
    if report:
        report(0, initial)
    for step in range(steps):
        index = torch.arange(step * batch_size, (step + 1) * batch_size) % frames
        loss = compute_loss(model, left[index], right[index], torch.ones(batch_size), config,
                            step_generator(seed, step))
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        if report and (step + 1) % 25 == 0:
            report(step + 1, measure(model, left, right, gt, config))
    if per_scale:
        per_scale(model, (left, right, gt))
    return initial, measure(model, left, right, gt, config)


@pytest.mark.slow
def test_overfitting_a_synthetic_pair_lowers_loss_and_disparity_error():
    torch.set_num_threads(1)
    (loss0, epe0), (loss1, epe1) = overfit(steps=30, frames=1)
    print(f"photometric {loss0:.4f} -> {loss1:.4f}, EPE {epe0:.2f} -> {epe1:.2f} px")
    assert loss1 < 0.95 * loss0
    assert epe1 < 0.7 * epe0


def test_config_defaults_are_the_papers():
    config = TrainConfig()
    assert (config.width, config.height, config.batch_size, config.epochs) == (1280, 384, 8, 30)
    assert (config.learning_rate, config.lr_step_epochs, config.lr_gamma) == (1e-4, 15, 0.1)
    assert config.window_fraction == 0.26 and config.smoothness_weight == 1e-3
    assert config.augment.jitter_probability == 0.99 and config.augment.flip_probability == 0.5
    with pytest.raises(ValueError, match="multiples of 32"):
        TrainConfig(width=100)


def test_dual_to_single_export_is_bit_identical(tmp_path):
    from ccnext_core.checkpoint import load_model, save_model
    from ccnext_core.network import to_single_view

    torch.manual_seed(1)
    dual = build_model(TrainConfig(width=64, height=32)).eval()
    left, right = torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        expected = dual(left, right)["left"][0]
        single = to_single_view(dual).eval()
        assert torch.equal(single(left, right)[0], expected)
        save_model(single, tmp_path / "single.pt")
        assert torch.equal(load_model(tmp_path / "single.pt")(left, right)[0], expected)


def test_bf16_autocast_step_is_finite():
    config = TrainConfig(width=64, height=32, batch_size=1, bf16=True)
    torch.manual_seed(0)
    model = build_model(config)
    loss = compute_loss(model, torch.rand(1, 3, 32, 64), torch.rand(1, 3, 32, 64), torch.ones(1), config)
    loss.total.backward()
    assert math.isfinite(loss.total.item())
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


class TinyPairs(torch.utils.data.Dataset):
    def __init__(self, n=2):
        generator = torch.Generator().manual_seed(5)
        self.images = torch.rand(n, 2, 3, 32, 64, generator=generator)

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return {"first": self.images[i, 0], "second": self.images[i, 1], "first_is_left": torch.tensor(True),
                "fx": torch.tensor(50.0), "baseline": torch.tensor(0.5)}


def test_resume_continues_exactly(tmp_path):
    config = TrainConfig(width=64, height=32, batch_size=1, epochs=2, max_steps_per_epoch=1, progress=False)
    data = TinyPairs()
    straight = train(config, data, tmp_path / "straight")
    train(TrainConfig(**{**config.__dict__, "epochs": 1}), data, tmp_path / "split")
    resumed = train(config, data, tmp_path / "split", resume=tmp_path / "split" / "epoch_001.pt")
    a = torch.load(straight, weights_only=True)["state_dict"]
    b = torch.load(resumed, weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    log = [json.loads(line) for line in (tmp_path / "split" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2]


def test_cli_train_on_bag_then_eval_then_load(tmp_path, capsys):
    synthetic = pytest.importorskip("ccnext_core.synthetic")
    from ccnext_core.checkpoint import load_model
    from ccnext_core.evaluate import main as eval_main

    config = synthetic.SceneConfig(width=128, height=64, fx=72.0, fy=72.0, cx=63.5, cy=31.5, frames=2,
                                   supersample=1)
    bag = tmp_path / "bag"
    synthetic.write_sample_bag(bag, config)
    out = tmp_path / "run"
    code = main(["--dataset", "bag", "--data", str(bag), "--val-bag", str(bag), "--out", str(out),
                 "--size", "128x64", "--epochs", "1", "--batch-size", "2", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    assert (out / "epoch_001.pt").is_file() and (out / "epoch_001.optim.pt").is_file()
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["epoch"] == 1 and log[-1]["val_epe"] > 0 and math.isfinite(log[-1]["val_loss"])
    single = out / "model_single.pt"
    code = eval_main(["--backend", "ccnext", "--weights", str(single), "--bag", str(bag), "--size", "128x64",
                      "--out", str(tmp_path / "eval")])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["images"] == 2 and summary["mean"]["epe"] > 0 and summary["mean"]["abs_rel"] > 0
    model = load_model(single)
    assert model.config.decoder == "single" and model.provenance["source"] == "ccnext-train"
    # The training checkpoint itself loads too (pruned to the single decoder).
    assert load_model(out / "epoch_001.pt").config.decoder == "single"


def test_cli_user_mistakes(tmp_path, capsys):
    assert main(["--dataset", "kitti", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip() == "error: --dataset kitti needs --split (an Eigen split file)"
    assert main(["--dataset", "bag", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                 "--size", "100x64"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert main(["--dataset", "folder", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--size", "128x64"]) == 2
    assert capsys.readouterr().err.startswith("error: --dataset folder needs")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="documented overfit run on the synthetic sequence")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    def report(step, values):
        print(f"step {step:4d}  photometric {values[0]:.4f}  EPE {values[1]:.2f} px  "
              f"({time.perf_counter() - start:.0f} s)", flush=True)

    def per_scale(model, data):
        from ccnext_core.convention import sigmoid_to_disparity

        left, right, gt = data
        with torch.no_grad():
            outputs = model.eval()(left, right)["left"]
        for scale, sigma in outputs.items():
            full = torch.nn.functional.interpolate(sigma, size=gt.shape[-2:], mode="bilinear")
            epe = float((sigmoid_to_disparity(full, gt.shape[-1], model.convention) - gt).abs().mean())
            print(f"first view, scale {scale} upsampled: EPE {epe:.2f} px")

    (l0, e0), (l1, e1) = overfit(args.steps, args.width, args.height, args.frames, learning_rate=args.lr,
                                 report=report, per_scale=per_scale)
    print(f"photometric -{100 * (1 - l1 / l0):.1f} %, EPE -{100 * (1 - e1 / e0):.1f} % "
          f"({np.round(e0, 2)} -> {np.round(e1, 2)} px)")
    sys.exit(0)
