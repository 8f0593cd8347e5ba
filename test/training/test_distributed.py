"""Data-parallel training: N processes (torchrun, gloo on CPU) train what one process trains on the same
global batch; rank 0 alone writes; a run resumes in another world size; per-sample random draws."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ccnext_core.training import distributed
from ccnext_core.training.train import TrainConfig, TrainingError, main, prepare_batch


@pytest.fixture
def one_thread():
    """One intra-op thread, like the spawned processes: the same summation order where possible."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _common(out):
    # 4 rendered pairs, global batch 4: one step per epoch; augmentation (jitter, flips) on.
    return ["--dataset", "synthetic", "--pairs", "4", "--size", "64x64", "--batch-size", "4",
            "--out", str(out),
            "--no-progress", "--no-pictures", "--seed", "3"]


def _state(path):
    return torch.load(path, weights_only=True)["state_dict"]


def _assert_close(a, b, steps, loose_share, lr=1e-4):
    """Parameters after ``steps`` Adam steps agree to what float noise allows. Adam's first step is
    ~lr * sign(gradient), so an element whose gradient is ~0 moves by +-lr on float noise alone, and
    later steps amplify such differences: every element must stay within 2 * lr * steps, and all but
    ``loose_share`` of the elements within 1e-6. The gradients themselves are compared tightly by
    test_ddp_gradients_equal_one_process_gradients, parameters after plain SGD steps by
    test_ddp_sgd_parameters_equal_one_process_parameters_to_float_tolerance."""
    assert a.keys() == b.keys()
    loose, total = 0, 0
    for key in a:
        if not a[key].is_floating_point():
            assert torch.equal(a[key], b[key]), key
            continue
        difference = (a[key] - b[key]).abs()
        assert difference.max() <= 2 * lr * steps + 1e-6, key
        loose += int((difference > 1e-6).sum())
        total += difference.numel()
    assert loose <= loose_share * total, f"{loose} of {total} elements differ by more than 1e-6"


def _start_checkpoint(path):
    """A dual model with non-zero attention BatchNorms to start both runs from (freshly built, their
    weights are 0: the output BatchNorm then normalises a constant, its gradient is rounding noise
    and Adam's first step, ~lr * sign(gradient), would turn that noise into lr-sized differences)."""
    from ccnext_core.training.train import _optimizer, build_model, save_checkpoint

    config = TrainConfig(width=64, height=64, batch_size=4)
    torch.manual_seed(11)
    model = build_model(config)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            torch.nn.init.uniform_(module.weight, 0.5, 1.5)
            torch.nn.init.uniform_(module.bias, -0.1, 0.1)
    optimizer, scheduler = _optimizer(model, config)
    save_checkpoint(model, optimizer, scheduler, path, 0, 0, config)
    return path


@pytest.mark.slow
def test_two_processes_train_what_one_does_and_resume_in_one(tmp_path, capsys, one_thread):
    one, two = tmp_path / "one", tmp_path / "two"
    start = ["--resume", str(_start_checkpoint(tmp_path / "start" / "epoch_000.pt"))]
    assert main(_common(one) + ["--epochs", "2"] + start) == 0, capsys.readouterr().err
    first_line = capsys.readouterr().out.splitlines()[0]
    assert first_line.startswith("ccnext-train: world_size 1, per-process batch 4")

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                          "--nproc_per_node", "2",
                          "-m", "ccnext_core.training.train", *_common(two), "--epochs", "1", *start],
                         capture_output=True, text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.splitlines()[0] == ("ccnext-train: world_size 2, per-process batch 2 (global 4), "
                                          "device cpu, autocast none")
    assert run.stdout.count("ccnext-train:") == 1      # rank 0 alone prints
    assert sorted(p.name for p in two.iterdir()) == ["epoch_001.optim.pt", "epoch_001.pt", "model_single.pt",
                                                     "train_log.jsonl"]
    log = [json.loads(line) for line in (two / "train_log.jsonl").read_text().splitlines()]
    assert log[0] == {**log[0], "event": "start", "world_size": 2, "per_process_batch": 2, "global_batch": 4}
    events = [r.get("event") for r in log]
    assert events.count("start") == 1 and events.count("epoch") == 1

    # Same parameters and BatchNorm statistics after the step as the one-process run ...
    one_state, two_state = _state(one / "epoch_001.pt"), _state(two / "epoch_001.pt")
    _assert_close(one_state, two_state, steps=1, loose_share=0.005)     # measured: 0.1 %
    moved = [k for k in one_state if "running_mean" in k and one_state[k].abs().max() > 0]
    assert moved, "the BatchNorm statistics must have been updated for the comparison to mean anything"
    assert torch.load(two / "model_single.pt", weights_only=True)["provenance"]["world_size"] == 2

    # ... and the two-process checkpoint resumes in one process to where one process gets.
    assert main(_common(two) + ["--epochs", "2", "--resume", str(two / "epoch_001.pt")]) == 0
    log = [json.loads(line) for line in (two / "train_log.jsonl").read_text().splitlines()]
    assert [r["world_size"] for r in log if r.get("event") == "start"] == [2, 1]
    # The second step sees the same pairs, draws and (up to the noise above) parameters: the same loss.
    one_log = [json.loads(line) for line in (one / "train_log.jsonl").read_text().splitlines()]
    second = [next(r for r in records if r.get("step") == 2 and "loss" in r) for records in (one_log, log)]
    assert second[1]["loss"] == pytest.approx(second[0]["loss"], rel=1e-4)
    _assert_close(_state(one / "epoch_002.pt"), _state(two / "epoch_002.pt"), steps=2, loose_share=0.5)


def _pairs():
    from ccnext_core.scenes.flyingthings import SynthConfig, SyntheticPairs

    data = SyntheticPairs(SynthConfig(width=64, height=64), 4, seed=3)
    return torch.utils.data.default_collate([{**data[i], "index": torch.tensor(i)} for i in range(4)])


def _gradients(model, batch, indices, network=None):
    """Gradients of one training step's loss on the pairs ``indices`` of ``batch`` (step 0 draws)."""
    from ccnext_core.training.train import compute_loss

    config = TrainConfig(width=64, height=64, batch_size=4)
    part = {k: v[indices] for k, v in batch.items()}
    generators = [distributed.sample_generator(3, 0, int(i)) for i in part["index"]]
    prepared = prepare_batch(part, config, generators)
    loss = compute_loss(network or model, prepared.first, prepared.second, prepared.direction, config,
                        generators)
    loss.total.backward()
    return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}


def _gradient_worker(rank, store, start, synchronise, out):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from ccnext_core.model.checkpoint import load_state_strict
    from ccnext_core.training.train import build_model

    torch.set_num_threads(1)
    # A file store in the test's folder: no port that another process on the machine could share.
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    model = build_model(TrainConfig(width=64, height=64))
    load_state_strict(model, torch.load(start, weights_only=True)["state_dict"], str(start))
    if synchronise:
        distributed.synchronise_batchnorm(model, "cpu")
    gradients = _gradients(model, _pairs(), [rank, rank + 2], DistributedDataParallel(model))
    if rank == 0:
        torch.save(gradients, out)
    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_gradients_equal_one_process_gradients(tmp_path, one_thread):
    from ccnext_core.model.checkpoint import load_state_strict
    from ccnext_core.training.train import build_model

    start = _start_checkpoint(tmp_path / "epoch_000.pt")
    model = build_model(TrainConfig(width=64, height=64))
    load_state_strict(model, torch.load(start, weights_only=True)["state_dict"], str(start))
    expected = _gradients(model, _pairs(), [0, 1, 2, 3])
    scale = max(float(g.abs().max()) for g in expected.values())

    def ddp_gradients(synchronise):
        out, store = tmp_path / f"grad_{synchronise}.pt", tmp_path / f"store_{synchronise}"
        torch.multiprocessing.spawn(_gradient_worker, args=(store, start, synchronise, out), nprocs=2)
        return torch.load(out, weights_only=True)

    def worst_error(gradients):
        assert gradients.keys() == expected.keys()
        return max(float((gradients[k] - expected[k]).abs().max()) for k in expected) / scale

    # Measured: 2e-4 to 6e-4 (float noise; auto-mask choices that are nearly tied can flip) ...
    assert worst_error(ddp_gradients(True)) < 2e-3
    # ... while per-process BatchNorm statistics train a different network (measured: 1.2-1.9).
    assert worst_error(ddp_gradients(False)) > 0.1


def _sgd_steps(model, batch, indices, steps, lr, network=None):
    """``steps`` plain SGD steps on the pairs ``indices`` of ``batch`` (step k uses step k's draws); the
    update is lr x gradient, continuous in the gradient, so float noise stays float-noise sized."""
    from ccnext_core.training.train import compute_loss

    config = TrainConfig(width=64, height=64, batch_size=4)
    optimizer = torch.optim.SGD(model.parameters(), lr=lr)
    part = {k: v[indices] for k, v in batch.items()}
    for step in range(steps):
        optimizer.zero_grad()
        generators = [distributed.sample_generator(3, step, int(i)) for i in part["index"]]
        prepared = prepare_batch(part, config, generators)
        compute_loss(network or model, prepared.first, prepared.second, prepared.direction, config,
                     generators).total.backward()
        optimizer.step()
    return {k: v.clone() for k, v in model.state_dict().items()}


def _sgd_worker(rank, store, start, steps, lr, out):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from ccnext_core.model.checkpoint import load_state_strict
    from ccnext_core.training.train import build_model

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    model = build_model(TrainConfig(width=64, height=64))
    load_state_strict(model, torch.load(start, weights_only=True)["state_dict"], str(start))
    distributed.synchronise_batchnorm(model, "cpu")
    state = _sgd_steps(model, _pairs(), [rank, rank + 2], steps, lr, DistributedDataParallel(model))
    if rank == 0:
        torch.save(state, out)
    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_sgd_parameters_equal_one_process_parameters_to_float_tolerance(tmp_path, one_thread):
    """The issue's check, tight: with an update continuous in the gradient (plain SGD; Adam's first step
    is ~lr * sign(gradient) and turns float noise on near-zero gradients into lr-sized moves), 2
    processes on halves of the global batch end where 1 process on the whole batch does."""
    from ccnext_core.model.checkpoint import load_state_strict
    from ccnext_core.training.train import build_model

    steps, lr = 3, 1e-2
    start = _start_checkpoint(tmp_path / "epoch_000.pt")
    model = build_model(TrainConfig(width=64, height=64))
    initial = torch.load(start, weights_only=True)["state_dict"]
    load_state_strict(model, initial, str(start))
    expected = _sgd_steps(model, _pairs(), [0, 1, 2, 3], steps, lr)
    out, store = tmp_path / "sgd.pt", tmp_path / "store_sgd"
    torch.multiprocessing.spawn(_sgd_worker, args=(store, start, steps, lr, out), nprocs=2)
    got = torch.load(out, weights_only=True)
    assert got.keys() == expected.keys()
    moved = max(float((expected[k] - initial[k]).abs().max()) for k in expected
                if expected[k].is_floating_point())
    worst = max(float((got[k].double() - expected[k].double()).abs().max()) for k in expected)
    assert moved > 1e-4                       # the steps moved the parameters ...
    # ... and both runs moved them alike: measured 9e-7 of a 0.47 move (float noise); a process that
    # stepped on its half of the batch alone would differ by a sizeable share of the move.
    assert worst < 1e-4 * moved, (worst, moved)


def test_global_batch_must_divide_by_the_processes(tmp_path, monkeypatch, capsys):
    assert TrainConfig(batch_size=8).per_process_batch(4) == 2
    with pytest.raises(TrainingError, match="divisible"):
        TrainConfig(batch_size=3).per_process_batch(2)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    code = main(["--dataset", "synthetic", "--pairs", "2", "--size", "64x64", "--batch-size", "3",
                 "--out", str(tmp_path / "o"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --batch-size 3 (the global batch) must be divisible by the number of "
                   "processes (2)"]
    assert not (tmp_path / "o").exists()


def test_context_from_environment():
    assert distributed.context_from_environment({}) == distributed.DistributedContext(0, 1, 0)
    context = distributed.context_from_environment({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})
    assert (context.rank, context.world_size, context.local_rank) == (3, 4, 1)
    assert context.is_distributed and not context.is_main
    with pytest.raises(ValueError, match="torchrun environment"):
        distributed.context_from_environment({"RANK": "x"})


def test_a_samples_draws_do_not_depend_on_its_batch():
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(3, 2, 3, 32, 32, generator=generator)

    def augmented(indices, step=5):
        batch = {"first": images[indices, 0], "second": images[indices, 1],
                 "first_is_left": torch.ones(len(indices), dtype=torch.bool)}
        generators = [distributed.sample_generator(1, step, i) for i in indices]
        return prepare_batch(batch, TrainConfig(width=64, height=64), generators)

    together, alone = augmented([0, 2]), augmented([2])
    assert torch.equal(together.first[1], alone.first[0]) and torch.equal(together.second[1], alone.second[0])
    assert together.direction[1] == alone.direction[0]
    assert not torch.equal(augmented([2], step=6).first[0], alone.first[0])

    from ccnext_core.training.losses import tie_break_noise

    like = torch.zeros(2, 1, 4, 4)
    noise = tie_break_noise(like, [distributed.sample_generator(1, 5, i) for i in (0, 2)])
    assert torch.equal(noise[1], tie_break_noise(like[:1], [distributed.sample_generator(1, 5, 2)])[0])


def test_synchronised_batchnorm_keeps_the_state_and_is_plain_batchnorm_in_one_process():
    from ccnext_core.model.config import CCNeXtConfig
    from ccnext_core.model.network import CCNeXt

    torch.manual_seed(0)
    model = CCNeXt(CCNeXtConfig(decoder="dual"))
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    distributed.synchronise_batchnorm(model, "cpu")
    kinds = {type(m) for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)}
    assert kinds == {distributed.GlobalBatchNorm2d}
    after = model.state_dict()
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before)
    norm = distributed.GlobalBatchNorm2d(4)
    plain = torch.nn.BatchNorm2d(4)
    x = torch.randn(2, 4, 5, 5)
    torch.testing.assert_close(norm(x), plain(x))
    torch.testing.assert_close(norm.running_var, plain.running_var)


def test_multi_gpu_command_is_documented():
    # the ccnext-train reference (linked from the README) lives in docs/TRAINING.md
    doc = (Path(__file__).resolve().parents[2] / "docs" / "TRAINING.md").read_text()
    assert "torchrun --nproc_per_node" in doc and "--dataset kitti" in doc
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert "](docs/TRAINING.md)" in readme
