"""Self-supervised training: learning on a synthetic sequence, the CLI loop train -> eval -> load,
resume, bf16, and the dual -> single export.

Run as a script for the documented overfit run (more steps, prints the figures):
    python test/training/test_train.py --steps 300
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from training_scene import layered_pair, to_tensor

from ccnext_core.training.train import (
    TrainConfig,
    build_model,
    compute_loss,
    main,
    step_generator,
    train,
)


def synthetic_sequence(width=128, height=64, frames=2):
    """First frames of H4's synthetic street at a small size: tensors and ground-truth disparity."""
    from ccnext_core.scenes import sample as synthetic

    fx = 360.77 * width / 640
    config = synthetic.SceneConfig(width=width, height=height, fx=fx, fy=fx, cx=width / 2 - 0.5,
                                   cy=height / 2 - 0.5, frames=frames, supersample=1)
    rendered = list(synthetic.render_sequence(config))

    def stack(images):
        return torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255 for i in images])

    gt = torch.stack([torch.from_numpy(fx * config.baseline / f.depth) for f in rendered])[:, None]
    return stack([f.left for f in rendered]), stack([f.right for f in rendered]), gt


def layered_sequence(width=128, height=64, frames=2):
    """Smooth-textured two-layer scenes (test/training_scene.py), disparities 6 and 14 px."""
    scenes = [layered_pair(seed=s, height=height, width=width, background=6, foreground=14, cell=16)
              for s in range(frames)]
    left = torch.cat([to_tensor(s["left"]) for s in scenes])
    right = torch.cat([to_tensor(s["right"]) for s in scenes])
    return left, right, torch.stack([torch.from_numpy(s["disparity"]) for s in scenes])[:, None]


@torch.no_grad()
def measure(model, left, right, gt, config):
    """(photometric loss, {scale: EPE px of the first view's disparity at that scale, upsampled})."""
    from ccnext_core.model.convention import sigmoid_to_disparity

    direction = torch.ones(left.shape[0])
    loss = compute_loss(model, left, right, direction, config, tie_break_std=0.0)
    outputs = model(left, right)["left"]
    epe = {}
    for scale, sigma in outputs.items():
        full = torch.nn.functional.interpolate(sigma, size=gt.shape[-2:], mode="bilinear")
        epe[scale] = float((sigmoid_to_disparity(full, gt.shape[-1], model.convention) - gt).abs().mean())
    return float(loss.photometric), epe


def overfit(data, steps, batch_size=2, learning_rate=2e-4, seed=0, report=None):
    """Train on a few frames without augmentation; returns the initial and final :func:`measure`."""
    left, right, gt = data
    height, width = left.shape[-2:]
    config = TrainConfig(width=width, height=height, batch_size=batch_size, learning_rate=learning_rate,
                         augmentation=False, seed=seed)
    torch.manual_seed(seed)
    model = build_model(config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=learning_rate)
    initial = measure(model, left, right, gt, config)
    if report:
        report(0, initial)
    for step in range(steps):
        index = torch.arange(step * batch_size, (step + 1) * batch_size) % left.shape[0]
        loss = compute_loss(model, left[index], right[index], torch.ones(batch_size), config,
                            step_generator(seed, step))
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        if report and (step + 1) % 25 == 0:
            report(step + 1, measure(model, left, right, gt, config))
    return initial, measure(model, left, right, gt, config)


@pytest.mark.slow
def test_overfitting_a_synthetic_pair_lowers_loss_and_disparity_error():
    # Each head must reach the narrow photometric basin from sigma ~ 0.5 (~37 px here); which heads get
    # there early depends on the initialisation (with this seed the coarsest does within 30 steps).
    # Scale 0 is followed by the documented run, `python test/training/test_train.py`.
    torch.set_num_threads(1)
    (loss0, epe0), (loss1, epe1) = overfit(layered_sequence(), steps=30)
    print(f"photometric {loss0:.4f} -> {loss1:.4f}, EPE by scale {epe0} -> {epe1}")
    assert loss1 < 0.85 * loss0
    assert epe1[3] < 0.5 * epe0[3]


def test_config_defaults_are_the_papers():
    config = TrainConfig()
    assert (config.width, config.height, config.batch_size, config.epochs) == (1280, 384, 8, 30)
    assert (config.learning_rate, config.lr_step_epochs, config.lr_gamma) == (1e-4, 15, 0.1)
    assert config.window_fraction == 0.26 and config.smoothness_weight == 1e-3
    assert config.augment.jitter_probability == 0.99 and config.augment.flip_probability == 0.5
    with pytest.raises(ValueError, match="multiples of 32"):
        TrainConfig(width=100)


def test_dual_to_single_export_is_bit_identical(tmp_path):
    from ccnext_core.model.checkpoint import load_model, save_model
    from ccnext_core.model.network import to_single_view

    torch.manual_seed(1)
    dual = build_model(TrainConfig(width=64, height=64)).eval()
    left, right = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        expected = dual(left, right)["left"][0]
        single = to_single_view(dual).eval()
        assert torch.equal(single(left, right)[0], expected)
        save_model(single, tmp_path / "single.pt")
        assert torch.equal(load_model(tmp_path / "single.pt")(left, right)[0], expected)


def test_bf16_autocast_step_is_finite():
    config = TrainConfig(width=64, height=64, batch_size=1, precision="bf16")
    torch.manual_seed(0)
    model = build_model(config)
    loss = compute_loss(model, torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64), torch.ones(1), config)
    loss.total.backward()
    assert math.isfinite(loss.total.item())
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())


class TinyPairs(torch.utils.data.Dataset):
    def __init__(self, n=2):
        generator = torch.Generator().manual_seed(5)
        self.images = torch.rand(n, 2, 3, 64, 64, generator=generator)

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return {"first": self.images[i, 0], "second": self.images[i, 1], "first_is_left": torch.tensor(True),
                "fx": torch.tensor(50.0), "baseline": torch.tensor(0.5)}


def test_resume_continues_exactly(tmp_path):
    config = TrainConfig(width=64, height=64, batch_size=1, epochs=2, max_steps_per_epoch=1, progress=False)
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
    synthetic = pytest.importorskip("ccnext_core.scenes.sample")
    from ccnext_core.evaluation.evaluate import main as eval_main
    from ccnext_core.model.checkpoint import load_model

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
    # ... and the node's offline pipeline runs the exported checkpoint over the same bag.
    from ccnext_core.bags.io import read_images
    from ccnext_ros.bag.cli import main as bag_main

    processed = tmp_path / "processed"
    code = bag_main(["process", str(bag), "-o", str(processed), "--weights", str(single),
                     "--param", "input_width=128", "--param", "input_height=64"])
    assert code == 0, capsys.readouterr().err
    depths = read_images(processed, "/stereo/depth")
    assert len(depths) == 2
    assert all(d.shape == (64, 128) and np.isfinite(d).any() for d in depths.values())


def test_cli_user_mistakes(tmp_path, capsys):
    assert main(["--dataset", "kitti", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip() == "error: --dataset kitti needs --split (an Eigen split file)"
    assert main(["--dataset", "bag", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                 "--size", "100x64"]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert main(["--dataset", "folder", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--size", "128x64"]) == 2
    assert capsys.readouterr().err.startswith("error: --dataset folder needs")
    import cv2

    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        cv2.imwrite(str(tmp_path / side / "a.png"), np.zeros((64, 64, 3), np.uint8))
    assert main(["--dataset", "folder", "--data", str(tmp_path / "left"), str(tmp_path / "right"),
                 "--out", str(tmp_path / "o"), "--size", "64x64", "--backbone-weights",
                 str(tmp_path / "pico.pth")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: checkpoint file not found")


@pytest.mark.slow
def test_profile_steps_curves_and_error_maps(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["--dataset", "synthetic", "--pairs", "2", "--val-pairs", "1", "--size", "64x64",
                 "--batch-size", "1", "--epochs", "1", "--profile-steps", "2", "--supervised-weight", "0.5",
                 "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "ccnext-train: world_size 1, per-process batch 1 (global 1), device cpu, autocast none"
    profile_line = next(line for line in lines if line.startswith("profile over 2 steps:"))
    assert all(f"{part} " in profile_line for part in ("data", "forward", "backward", "optimizer"))
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert log[0]["event"] == "start" and log[0]["world_size"] == 1 and log[0]["per_process_batch"] == 1
    profile = next(r for r in log if r.get("event") == "profile")
    parts = [profile[f"{p}_s"] for p in ("data", "forward", "backward", "optimizer")]
    assert all(p > 0 for p in parts) and sum(parts) == pytest.approx(profile["total_s"])
    epoch = next(r for r in log if r.get("event") == "epoch")
    assert epoch["val_epe"] > 0 and epoch["val_abs_rel"] > 0 and epoch["train_supervised"] > 0
    curves = cv2.imread(str(out / "train_curves.png"))
    assert curves is not None and curves.shape[1] > curves.shape[0] and curves.std() > 0
    picture = cv2.imread(str(out / "val_error_epoch_001.png"))
    # ccnext-eval's figure: three 64x64 panels (input, depth, AbsRel) plus title strips, colour bars, legend
    assert picture is not None and picture.shape[1] == 64 and picture.shape[0] > 3 * 64 and picture.std() > 0


@pytest.mark.slow
def test_fp16_autocast_uses_a_grad_scaler(tmp_path):
    config = TrainConfig(width=64, height=64, batch_size=1, epochs=1, max_steps_per_epoch=1, progress=False,
                         precision="fp16", pictures=False)
    single = train(config, TinyPairs(), tmp_path)
    state = torch.load(tmp_path / "epoch_001.optim.pt", weights_only=True)
    assert "grad_scaler" in state and state["grad_scaler"]["scale"] > 0
    log = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert log[0]["autocast"] == "float16" and math.isfinite(next(r for r in log if "loss" in r)["loss"])
    assert torch.load(single, weights_only=True)["provenance"]["precision"] == "fp16"


def test_channels_last_gives_the_same_loss():
    torch.manual_seed(0)
    model = build_model(TrainConfig(width=64, height=64))
    first, second = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    losses = [compute_loss(model.to(memory_format=memory), first, second, torch.ones(2),
                           TrainConfig(width=64, height=64, channels_last=flag), tie_break_std=0.0).total
              for flag, memory in ((False, torch.contiguous_format), (True, torch.channels_last))]
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-4, atol=1e-6)


def test_supervised_term_is_the_width_normalised_disparity_error():
    from ccnext_core.model.convention import DisparityConvention, disparity_to_sigmoid
    from ccnext_core.training.losses import supervised_disparity_loss

    convention = DisparityConvention()
    gt = torch.full((2, 1, 32, 64), 10.0)
    gt[1, 0, :4] = float("nan")                       # no ground truth there: ignored
    exact = {s: torch.full((2, 1, 32 >> s, 64 >> s), float(disparity_to_sigmoid(10.0, 64, convention)))
             for s in range(4)}
    assert float(supervised_disparity_loss(exact, gt, convention)) < 1e-5
    off = {s: torch.full_like(v, float(disparity_to_sigmoid(12.0, 64, convention))) for s, v in exact.items()}
    assert float(supervised_disparity_loss(off, gt, convention)) == pytest.approx(2 / 64, rel=1e-4)


def test_a_flip_mirrors_the_ground_truth():
    from ccnext_core.training.augment import AugmentConfig
    from ccnext_core.training.train import prepare_batch

    gt = torch.arange(8.0).reshape(1, 1, 1, 8).expand(1, 1, 2, 8)
    batch = {"first": torch.rand(1, 3, 2, 8), "second": torch.rand(1, 3, 2, 8),
             "first_is_left": torch.tensor([True]), "gt_disparity": gt, "gt_disparity_second": gt + 1}
    flips = AugmentConfig(flip_probability=1.0, jitter_probability=0)
    always = TrainConfig(width=64, height=64, augment=flips)
    prepared = prepare_batch(batch, always, [torch.Generator().manual_seed(0)])
    assert torch.equal(prepared.gt_first, gt.flip(-1)) and torch.equal(prepared.gt_second, gt.flip(-1) + 1)
    assert torch.equal(prepared.first, batch["first"].flip(-1)) and float(prepared.direction[0]) == -1


def test_time_limit_stops_with_a_checkpoint_and_export(tmp_path):
    config = TrainConfig(width=64, height=64, batch_size=1, epochs=3, progress=False, pictures=False,
                         time_limit_s=1e-9)
    single = train(config, TinyPairs(), tmp_path)
    assert single.is_file() and (tmp_path / "epoch_001.pt").is_file()
    assert not (tmp_path / "epoch_002.pt").exists()
    log = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["event"] == "time_limit" and log[-1]["step"] == 1


def test_supervised_weight_needs_ground_truth(tmp_path, capsys):
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        cv2.imwrite(str(tmp_path / side / "a.png"), np.zeros((64, 64, 3), np.uint8))
    code = main(["--dataset", "folder", "--data", str(tmp_path / "left"), str(tmp_path / "right"), "--out",
                 str(tmp_path / "o"), "--size", "64x64", "--supervised-weight", "1"])
    assert code == 2
    assert capsys.readouterr().err.strip() == ("error: --supervised-weight needs ground truth; "
                                               "--dataset folder has none")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="documented overfit run on a synthetic sequence")
    parser.add_argument("--scene", choices=("street", "layered"), default="street")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--lr", type=float, default=2e-4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()

    def report(step, values):
        scales = "  ".join(f"s{k} {v:6.2f}" for k, v in values[1].items())
        elapsed = time.perf_counter() - start
        print(f"step {step:4d}  photometric {values[0]:.4f}  EPE px {scales}  ({elapsed:.0f} s)", flush=True)

    make = synthetic_sequence if args.scene == "street" else layered_sequence
    (l0, e0), (l1, e1) = overfit(make(args.width, args.height, args.frames), args.steps, args.batch_size,
                                 args.lr, report=report)
    print(f"photometric {l0:.4f} -> {l1:.4f} (-{100 * (1 - l1 / l0):.1f} %); scale-0 EPE {e0[0]:.2f} -> "
          f"{e1[0]:.2f} px (-{100 * (1 - e1[0] / e0[0]):.1f} %)")
    sys.exit(0)


def test_cli_bag_dataset_with_per_camera_stamps(tmp_path, capsys):
    from ccnext_core.training.train import _parser, build_datasets

    bare = str(Path(__file__).resolve().parents[2] / "bags" / "synthetic_kitti_bare.mcap")
    common = ["--dataset", "bag", "--data", bare, "--out", str(tmp_path / "o"), "--size", "64x64",
              "--epochs", "1", "--no-progress"]
    assert main(common) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no synchronised stereo pairs") and "--approximate-sync" in err
    assert not (tmp_path / "o" / "epoch_001.pt").exists()
    train_set, val_set = build_datasets(_parser().parse_args(common + ["--approximate-sync", "--sync-slop",
                                                                       "0.005"]), 64, 64)
    assert len(train_set) == 8 and val_set is None and train_set[0]["first"].shape == (3, 64, 64)
    assert main(common + ["--approximate-sync", "--sync-slop", "0"]) == 2
    assert "--sync-slop must be > 0" in capsys.readouterr().err
