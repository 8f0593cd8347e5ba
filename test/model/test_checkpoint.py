"""Checkpoints: the project format, the authors' release layout, and the reference forward pass."""

import pytest
import torch
from _reference_ccnext import (
    convert_single_decoder,
    randomise,
    read_key_list,
    reference_encoder,
    reference_reduced_decoder,
)

from ccnext_core.errors import CheckpointError
from ccnext_core.model.checkpoint import (
    FORMAT,
    load_backbone_weights,
    load_model,
    project_to_reference,
    reference_to_project,
    save_model,
)
from ccnext_core.model.config import CCNeXtConfig
from ccnext_core.model.convention import DisparityConvention
from ccnext_core.model.network import CCNeXt

H, W = 64, 256  # attention maps 64, 32, 16 columns wide: max_w 16, 8, 4


def _images(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, H, W, generator=gen), torch.rand(1, 3, H, W, generator=gen)


def _reference_outputs(encoder_sd, reduced_sd, left, right):
    with torch.no_grad():
        return reference_reduced_decoder(*reference_encoder(left, right, encoder_sd), reduced_sd)


def _max_diff(a, b):
    return max((a[s] - b[s]).abs().max().item() for s in range(4))


def _in_repo_reference_layout(dual):
    """Reference-layout state dicts built from the inverse mapping (runs without ../shared)."""
    model = CCNeXt(CCNeXtConfig(decoder="dual" if dual else "single"))
    encoder_sd, decoder_sd = project_to_reference(model.state_dict())
    return randomise(encoder_sd, seed=1), randomise(decoder_sd, seed=2)


def _shapes(state):
    return {k: list(v.shape) for k, v in state.items()}


# --- key layout ---------------------------------------------------------------------------------------

def test_project_layout_maps_to_exact_reference_key_lists(shared_dir):
    keys = shared_dir / "reference" / "checkpoint_keys"
    for decoder, listing in (("single", "decoder_reduced.txt"), ("dual", "decoder_dual.txt")):
        encoder_sd, decoder_sd = project_to_reference(CCNeXt(CCNeXtConfig(decoder=decoder)).state_dict())
        assert _shapes(encoder_sd) == _shapes(read_key_list(keys / "encoder.txt"))
        want = read_key_list(keys / listing)
        assert _shapes(decoder_sd) == _shapes(want)
        assert list(decoder_sd) == list(want)  # same module order


@pytest.mark.parametrize("dual", [False, True])
def test_reference_key_round_trip(dual):
    encoder_sd, decoder_sd = _in_repo_reference_layout(dual)
    state = reference_to_project(encoder_sd, decoder_sd)
    model = CCNeXt(CCNeXtConfig(decoder="dual" if dual else "single"))
    assert _shapes(state) == _shapes(model.state_dict())
    back_encoder, back_decoder = project_to_reference(state)
    assert list(back_encoder) == list(encoder_sd) and list(back_decoder) == list(decoder_sd)
    assert all(back_encoder[k] is encoder_sd[k] for k in encoder_sd)
    assert all(back_decoder[k] is decoder_sd[k] for k in decoder_sd)


def test_unknown_reference_key_is_reported():
    encoder_sd, decoder_sd = _in_repo_reference_layout(dual=False)
    encoder_sd["encoder.head.fc.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match="encoder.head.fc.weight"):
        reference_to_project(encoder_sd, decoder_sd)


# --- reproducing the reference network ------------------------------------------------------------------

def test_release_dir_reproduces_reference_forward(tmp_path):
    encoder_sd, reduced_sd = _in_repo_reference_layout(dual=False)
    torch.save(encoder_sd, tmp_path / "encoder.pth")
    torch.save(reduced_sd, tmp_path / "decoder_reduced.pt")
    left, right = _images()
    want = _reference_outputs(encoder_sd, reduced_sd, left, right)
    for banded in (False, True):
        model = load_model(tmp_path, config=CCNeXtConfig(banded_attention=banded))
        assert not model.training
        with torch.no_grad():
            got = model(left, right)
        assert _max_diff(got, want) <= 1e-4
    # The comparison is sensitive to the attention blocks (randomised BN: they are no identities).
    no_attention = dict(encoder_sd)
    for n in (1, 2, 3):
        no_attention[f"ca_{n}.W.1.weight"] = torch.zeros_like(encoder_sd[f"ca_{n}.W.1.weight"])
        no_attention[f"ca_{n}.W.1.bias"] = torch.zeros_like(encoder_sd[f"ca_{n}.W.1.bias"])
    assert _max_diff(_reference_outputs(no_attention, reduced_sd, left, right), want) > 1e-3


def test_dual_release_pair_is_converted_to_single(tmp_path):
    encoder_sd, dual_sd = _in_repo_reference_layout(dual=True)
    torch.save(encoder_sd, tmp_path / "enc.pth")
    torch.save(dual_sd, tmp_path / "dec.pth")
    model = load_model((tmp_path / "enc.pth", tmp_path / "dec.pth"))
    assert model.config.decoder == "single" and len(model.decoder.branches) == 1
    left, right = _images(seed=3)
    want = _reference_outputs(encoder_sd, convert_single_decoder(dual_sd), left, right)
    with torch.no_grad():
        assert _max_diff(model(left, right), want) <= 1e-4


def test_shared_key_lists_reproduce_reference_forward(shared_dir, tmp_path):
    keys = shared_dir / "reference" / "checkpoint_keys"
    encoder_sd = randomise(read_key_list(keys / "encoder.txt"), seed=4)
    dual_sd = randomise(read_key_list(keys / "decoder_dual.txt"), seed=5)
    reduced_sd = convert_single_decoder(dual_sd)
    assert _shapes(reduced_sd) == _shapes(read_key_list(keys / "decoder_reduced.txt"))
    torch.save(encoder_sd, tmp_path / "encoder.pth")
    torch.save(dual_sd, tmp_path / "decoder.pth")
    left, right = _images(seed=6)
    with torch.no_grad():
        got = load_model(tmp_path)(left, right)
    assert _max_diff(got, _reference_outputs(encoder_sd, reduced_sd, left, right)) <= 1e-4


# --- project format --------------------------------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    encoder_sd, decoder_sd = _in_repo_reference_layout(dual=False)
    config = CCNeXtConfig(window_fraction=0.3)
    convention = DisparityConvention(min_depth=0.2, max_depth=50.0, virtual_baseline=0.12, fx_normalised=0.6)
    model = CCNeXt(config, convention)
    model.load_state_dict(reference_to_project(encoder_sd, decoder_sd))
    path = tmp_path / "sub" / "model.pt"
    save_model(model, path, source="unit test", epoch=3)
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == FORMAT and payload["provenance"] == {"source": "unit test", "epoch": 3}
    loaded = load_model(path)
    assert loaded.config == config and loaded.convention == convention
    assert loaded.provenance["epoch"] == 3
    left, right = _images()
    model.eval()
    with torch.no_grad():
        a, b = model(left, right), loaded(left, right)
    assert all(torch.equal(a[s], b[s]) for s in range(4))


def test_saved_dual_model_loads_as_single(tmp_path):
    model = CCNeXt(CCNeXtConfig(decoder="dual"))
    save_model(model, tmp_path / "dual.pt")
    loaded = load_model(tmp_path / "dual.pt")
    assert loaded.config.decoder == "single"


def _corrupt(tmp_path, edit):
    model = CCNeXt()
    save_model(model, tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    edit(payload["state_dict"])
    torch.save(payload, tmp_path / "bad.pt")
    return tmp_path / "bad.pt"


def test_missing_unexpected_and_mismatched_keys_are_listed(tmp_path):
    def edit(state):
        del state["decoder.branches.0.heads.0.conv.weight"]
        state["decoder.extra.weight"] = torch.zeros(3)
        state["encoder.attention.0.query.bias"] = torch.zeros(7)

    with pytest.raises(CheckpointError) as info:
        load_model(_corrupt(tmp_path, edit))
    message = str(info.value)
    assert "1 missing keys: decoder.branches.0.heads.0.conv.weight" in message
    assert "1 unexpected keys: decoder.extra.weight" in message
    assert "encoder.attention.0.query.bias: file [7] vs model [64]" in message


def test_release_file_with_wrong_shape_is_reported(tmp_path):
    encoder_sd, decoder_sd = _in_repo_reference_layout(dual=False)
    encoder_sd["ca_1.Q.weight"] = torch.zeros(64, 64, 3, 3)
    torch.save(encoder_sd, tmp_path / "encoder.pth")
    torch.save(decoder_sd, tmp_path / "decoder_reduced.pt")
    with pytest.raises(CheckpointError, match=r"encoder.attention.0.query.weight: file \[64, 64, 3, 3\]"):
        load_model(tmp_path)


def test_unusable_paths_and_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "nothing.pt")
    with pytest.raises(CheckpointError, match="no decoder file"):
        load_model(tmp_path)
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_model(tmp_path / "junk.pt")
    torch.save({"format": "other/9"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="is not a ccnext_ros/1 checkpoint"):
        load_model(tmp_path / "other.pt")
    torch.save({"model": {"a": torch.zeros(1)}}, tmp_path / "encoder.pth")
    torch.save({"a": torch.zeros(1)}, tmp_path / "decoder.pth")
    with pytest.raises(CheckpointError, match="plain state dict"):
        load_model(tmp_path)
    with pytest.raises(CheckpointError, match="expected"):
        load_model([tmp_path / "encoder.pth"])


# --- ImageNet backbone initialisation --------------------------------------------------------------------

def _timm_pico_state(seed=0):
    """A convnext_pico state dict in timm's layout (patchify stem, head), built by name."""
    gen = torch.Generator().manual_seed(seed)
    own = CCNeXt().encoder.backbone.state_dict()
    state = {"stem.0.weight": torch.randn(64, 3, 4, 4, generator=gen),
             "stem.0.bias": torch.randn(64, generator=gen),
             "head.norm.weight": torch.ones(512), "head.norm.bias": torch.zeros(512),
             "head.fc.weight": torch.zeros(1000, 512), "head.fc.bias": torch.zeros(1000)}
    for key, value in own.items():
        if key.startswith("stem."):
            continue
        timm_key = (key.replace("stem_norm.", "stem.1.").replace("downsample.norm.", "downsample.0.")
                    .replace("downsample.conv.", "downsample.1.").replace(".fc1.", ".mlp.fc1.")
                    .replace(".fc2.", ".mlp.fc2."))
        state[timm_key] = torch.randn(value.shape, generator=gen)
    return state


@pytest.mark.parametrize("wrapped", [False, True])
def test_load_backbone_weights_from_timm_layout(tmp_path, wrapped):
    timm_state = _timm_pico_state()
    torch.save({"state_dict": timm_state} if wrapped else timm_state, tmp_path / "pico.pth")
    model = CCNeXt()
    stem_before = {k: v.clone() for k, v in model.encoder.backbone.stem.state_dict().items()}
    loaded = load_backbone_weights(model, tmp_path / "pico.pth")
    backbone = model.encoder.backbone
    assert len(loaded) == len(backbone.state_dict()) - len(stem_before)
    assert torch.equal(backbone.stem_norm.weight, timm_state["stem.1.weight"])
    assert torch.equal(backbone.stages[2].downsample.conv.weight, timm_state["stages.2.downsample.1.weight"])
    fc2 = timm_state["stages.3.blocks.1.mlp.fc2.weight"]
    assert torch.equal(backbone.stages[3].blocks[1].fc2.weight, fc2)
    assert torch.equal(backbone.stages[0].blocks[0].gamma, timm_state["stages.0.blocks.0.gamma"])
    assert all(torch.equal(v, backbone.stem.state_dict()[k]) for k, v in stem_before.items())


def test_load_backbone_weights_rejects_other_networks(tmp_path):
    timm_state = _timm_pico_state()
    del timm_state["stages.1.blocks.0.norm.weight"]
    timm_state["stages.0.blocks.0.conv_dw.weight"] = torch.zeros(96, 1, 7, 7)
    torch.save(timm_state, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match=r"stages.1.blocks.0.norm.weight.*file \[96, 1, 7, 7\]"):
        load_backbone_weights(CCNeXt(), tmp_path / "other.pth")
