"""Weights on disk: the project's own format and the authors' release files.

Project format (``save_model`` / ``load_model``): one ``torch.save`` file holding plain data only, so it
loads with ``weights_only=True``::

    {"format": "ccnext_ros/1", "config": CCNeXtConfig.to_dict(), "convention": asdict(DisparityConvention),
     "state_dict": {...}, "provenance": {...}}

Authors' release (alelopes/CCNext): ``encoder.pth`` (ConvnextCAEncoder state dict, 184 keys) plus either
``decoder_reduced.pt`` (IDEP_Skip, 75 keys) or the dual ``decoder.pth`` (IDEP_Skip_Dual, 108 keys), plain
state dicts as the reference's ``load_state_dict`` expects. ``reference_to_project`` maps them onto this
package's module names; a dual decoder is then pruned to the single one (the reference's
convert_single_decoder, lossless for the first view).
"""

from __future__ import annotations

import dataclasses
import os
import stat
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import BinaryIO

import torch

from ccnext_core.errors import CheckpointError
from ccnext_core.paths import kind_of, shown_path

from .config import CCNeXtConfig
from .convention import DisparityConvention
from .convnext import DEPTHS, timm_to_backbone
from .decoder import SKIP_LEVELS
from .network import CCNeXt, to_single_view

FORMAT = "ccnext_ros/1"
RELEASE_ENCODER = "encoder.pth"
# Names the reference's README / convert_single_decoder.py use for the single decoder, then the dual one.
RELEASE_DECODERS = ("decoder_reduced.pt", "reduced_icep.pt", "decoder.pth")
_UPCONV_ORDER = [f"{i}_{j}" for i in range(4, -1, -1) for j in (0, 1)]

StateDict = dict[str, torch.Tensor]
PathLike = str | os.PathLike


def _encoder_prefixes() -> list[tuple[str, str]]:
    """(reference prefix, project prefix) pairs of the encoder file, in the reference's key order."""
    pairs = [("encoder.stem_0.0.", "encoder.backbone.stem.conv."),
             ("encoder.stem_0.1.", "encoder.backbone.stem.norm."),
             ("encoder.stem_0.2.", "encoder.backbone.stem.expand."),
             ("encoder.stem_0.4.", "encoder.backbone.stem.project."),
             ("encoder.stem_1.", "encoder.backbone.stem_norm.")]
    for n, depth in enumerate(DEPTHS):
        ref, own = f"encoder.stages_{n}.", f"encoder.backbone.stages.{n}."
        if n > 0:
            pairs += [(ref + "downsample.0.", own + "downsample.norm."),
                      (ref + "downsample.1.", own + "downsample.conv.")]
        for m in range(depth):
            for src, dst in (("gamma", "gamma"), ("conv_dw.", "conv_dw."), ("norm.", "norm."),
                             ("mlp.fc1.", "fc1."), ("mlp.fc2.", "fc2.")):
                pairs.append((f"{ref}blocks.{m}.{src}", f"{own}blocks.{m}.{dst}"))
    for n in range(3):
        own = f"encoder.attention.{n}."
        pairs += [(f"ca_{n + 1}.V.", own + "value."), (f"ca_{n + 1}.W.", own + "out."),
                  (f"ca_{n + 1}.Q.", own + "query."), (f"ca_{n + 1}.K.", own + "key.")]
    return pairs


def _decoder_prefixes(dual: bool) -> list[tuple[str, str]]:
    """(reference prefix, project prefix) pairs of the decoder file (module order of IDEP_Skip[_Dual])."""
    pairs = []
    for index, level in enumerate(SKIP_LEVELS):
        own = f"decoder.skips.{level}."
        pairs += [(f"decoder.{index}.g.0.", own + "conv1."), (f"decoder.{index}.g.1.", own + "bn1."),
                  (f"decoder.{index}.W.0.", own + "conv2."), (f"decoder.{index}.W.1.", own + "bn2.")]
    branches = 2 if dual else 1
    for b in range(branches):
        for k, name in enumerate(_UPCONV_ORDER):
            pairs.append((f"decoder.{3 + 10 * b + k}.conv.conv.",
                          f"decoder.branches.{b}.upconvs.{name}.conv."))
    heads_start = 3 + 10 * branches
    for s in range(4):
        for b in range(branches):
            pairs.append((f"decoder.{heads_start + branches * s + b}.conv.",
                          f"decoder.branches.{b}.heads.{s}.conv."))
    for level in range(5):
        for b in range(branches):
            pairs.append((f"middle.{branches * level + b}.", f"decoder.branches.{b}.fusion.{level}."))
    return pairs


def _remap(state: Mapping[str, torch.Tensor], pairs: list[tuple[str, str]], what: str) -> StateDict:
    """Rename by longest matching prefix; the result follows the order of ``pairs`` (then of ``state``)."""
    by_length = sorted(range(len(pairs)), key=lambda i: len(pairs[i][0]), reverse=True)
    renamed: list[tuple[int, str, torch.Tensor]] = []
    unknown = []
    for key, value in state.items():
        for i in by_length:
            src, dst = pairs[i]
            if key.startswith(src):
                renamed.append((i, dst + key[len(src):], value))
                break
        else:
            unknown.append(key)
    if unknown:
        raise CheckpointError(f"{what}: {len(unknown)} unrecognised keys: {_sample(unknown)}")
    renamed.sort(key=lambda item: item[0])  # stable: keeps weight, bias, ... order inside a module
    return {key: value for _, key, value in renamed}


def _is_dual_reference(decoder_state: Mapping[str, torch.Tensor]) -> bool:
    return "middle.9.weight" in decoder_state


def reference_to_project(encoder_state: Mapping[str, torch.Tensor],
                         decoder_state: Mapping[str, torch.Tensor]) -> StateDict:
    """Authors' (encoder, IDEP_Skip or IDEP_Skip_Dual) state dicts -> one CCNeXt state dict.

    A dual decoder maps to the dual layout (``decoder.branches.1.*`` present). Pure: tensors are shared,
    not copied. Raises CheckpointError on keys it does not know.
    """
    state = _remap(encoder_state, _encoder_prefixes(), "encoder state dict")
    dual = _is_dual_reference(decoder_state)
    state.update(_remap(decoder_state, _decoder_prefixes(dual), "decoder state dict"))
    return state


def project_to_reference(state: Mapping[str, torch.Tensor]) -> tuple[StateDict, StateDict]:
    """Inverse of ``reference_to_project``: CCNeXt state dict -> (encoder, decoder) reference state dicts."""
    dual = any(k.startswith("decoder.branches.1.") for k in state)
    encoder = {k: v for k, v in state.items() if k.startswith("encoder.")}
    decoder = {k: v for k, v in state.items() if not k.startswith("encoder.")}
    swap = [(own, ref) for ref, own in _encoder_prefixes()]
    swap_decoder = [(own, ref) for ref, own in _decoder_prefixes(dual)]
    return _remap(encoder, swap, "project encoder"), _remap(decoder, swap_decoder, "project decoder")


def _sample(keys: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_state_strict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """load_state_dict(strict=True) with one CheckpointError listing missing/unexpected keys and shape
    mismatches (``key: file [..] vs model [..]``)."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [f"{k}: file {list(state[k].shape)} vs model {list(v.shape)}"
                  for k, v in expected.items()
                  if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != v.shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {_sample(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {_sample(unexpected)}")
    if mismatched:
        problems.append(f"{len(mismatched)} shape mismatches: {_sample(mismatched)}")
    if problems:
        raise CheckpointError(f"{source} does not match the network: " + "; ".join(problems))
    model.load_state_dict(state, strict=True)


def _open_weights(path: Path) -> BinaryIO:
    """`path` opened for reading if it is a regular file; CheckpointError naming it otherwise, at once.

    Opened with O_NONBLOCK and checked with fstat on that descriptor (ccnext_core.paths does the same
    for the other user paths): a FIFO or a device given as weights would block torch.load forever.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as err:
        raise CheckpointError(f"checkpoint file not found: {shown_path(path)}") from err
    except OSError as err:   # a socket cannot be opened (ENXIO): say what it is
        try:
            kind = kind_of(os.stat(path).st_mode)
        except OSError:
            kind = ""
        problem = f"is {kind}, not a regular file" if kind and kind != "a regular file" else \
            f"cannot be read: {err.strerror or err}"
        raise CheckpointError(f"weights {shown_path(path)} {problem}") from err
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise CheckpointError(f"weights {shown_path(path)} is {kind_of(mode)}, not a regular file")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _torch_load(path: Path) -> object:
    with _open_weights(path) as file:
        try:
            with warnings.catch_warnings():  # e.g. "Detected pickle protocol 4": noise before our own error
                warnings.simplefilter("ignore", UserWarning)
                return torch.load(file, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many types (pickle, zip, runtime) for one cause: unreadable
            problem = _load_problem(file, err)
            shown = shown_path(path)
            raise CheckpointError(f"cannot read {shown} as a torch weights file: {problem}") from err


def _load_problem(file: BinaryIO, err: Exception) -> str:
    """Why torch.load failed, in one line and without torch's advice to load with weights_only=False:
    that would run whatever code the file holds, and no weights file this package reads needs it."""
    file.seek(0)
    is_zip_like = file.read(2) == b"PK"
    if is_zip_like and zipfile.is_zipfile(file) and "Weights only load failed" in str(err):
        return ("it holds pickled Python objects besides tensors and plain data (not a ccnext_ros "
                "checkpoint or an authors' release file); refused, as loading them would run code "
                "from the file")
    if is_zip_like:
        return "the zip archive is damaged or truncated"
    return "it is not a checkpoint (torch.save writes a zip archive)"


def _plain_state_dict(obj: object, path: Path) -> StateDict:
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"{path} is not a plain state dict (name -> tensor), as the authors' "
                              "release files are")
    return dict(obj)


def save_model(model: CCNeXt, path: PathLike, **provenance: object) -> None:
    """Write ``model`` in the project format; ``provenance`` values must be plain Python data
    (str, int, float, bool, None, lists/dicts of those), e.g. ``source="kitti", epoch=3``."""
    payload = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "convention": dataclasses.asdict(model.convention),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "provenance": dict(provenance),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, path)


def _release_paths(path: PathLike | Sequence[PathLike]) -> tuple[Path, Path] | None:
    if isinstance(path, (list, tuple)):
        if len(path) != 2:
            raise CheckpointError(f"expected (encoder, decoder) paths, got {len(path)} paths")
        return Path(path[0]), Path(path[1])
    directory = Path(path)
    if not directory.is_dir():
        return None
    for name in RELEASE_DECODERS:
        if (directory / name).is_file():
            return directory / RELEASE_ENCODER, directory / name
    raise CheckpointError(f"{directory} holds no decoder file (one of {', '.join(RELEASE_DECODERS)})")


def load_model(path: PathLike | Sequence[PathLike], device: str | torch.device = "cpu",
               config: CCNeXtConfig | None = None,
               convention: DisparityConvention | None = None) -> CCNeXt:
    """A single-decoder CCNeXt in eval mode on ``device`` with ``model.convention`` set.

    ``path``: a project file; or the authors' release as a directory (``encoder.pth`` + a decoder file)
    or an (encoder, decoder) pair of paths, a dual decoder being pruned to the single one. For release
    files, ``config`` (default: window fraction 0.26, as released) and ``convention`` (default: the
    reference's 0.1/100, baseline 0.1, fx 0.58 W) describe how they were trained; a project file carries
    both and keeps its own unless they are given. Raises CheckpointError.
    """
    release = _release_paths(path)
    if release is not None:
        encoder_state = _plain_state_dict(_torch_load(release[0]), release[0])
        decoder_state = _plain_state_dict(_torch_load(release[1]), release[1])
        dual = _is_dual_reference(decoder_state)
        base = config or CCNeXtConfig()
        model = CCNeXt(dataclasses.replace(base, decoder="dual" if dual else "single"),
                       convention or DisparityConvention())
        load_state_strict(model, reference_to_project(encoder_state, decoder_state),
                          f"{release[0]} + {release[1]}")
    else:
        model = _load_project_file(Path(path), config, convention)
    if model.config.decoder == "dual":
        model = to_single_view(model)
    return model.to(device).eval()


def _load_project_file(path: Path, config: CCNeXtConfig | None,
                       convention: DisparityConvention | None) -> CCNeXt:
    payload = _torch_load(path)
    if not isinstance(payload, Mapping) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, Mapping) else type(payload).__name__
        raise CheckpointError(f"{path} is not a {FORMAT} checkpoint (format: {found!r}); for the authors' "
                              "release pass their directory or the (encoder.pth, decoder) paths")
    try:
        file_config = CCNeXtConfig.from_dict(payload["config"])
        file_convention = DisparityConvention(**payload["convention"])
        state = payload["state_dict"]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: malformed {FORMAT} header: {err}") from err
    chosen = config or file_config
    if chosen.decoder != file_config.decoder:
        chosen = dataclasses.replace(chosen, decoder=file_config.decoder)
    model = CCNeXt(chosen, convention or file_convention)
    load_state_strict(model, state, str(path))
    model.provenance = dict(payload.get("provenance", {}))
    return model


def load_backbone_weights(model: CCNeXt, path: PathLike) -> list[str]:
    """Initialise the backbone from a timm ``convnext_pico`` state dict file (e.g. ImageNet weights).

    Everything but CCNeXt's own stem (timm's patchify ``stem.0`` has no counterpart) is loaded; the
    classifier head is ignored. Accepts a plain state dict or a {"state_dict"|"model": ...} wrapper.
    Returns the backbone keys that were loaded. Raises CheckpointError if any other backbone tensor is
    missing or mis-shaped.
    """
    path = Path(path)
    obj = _torch_load(path)
    if isinstance(obj, Mapping):
        for wrapper in ("state_dict", "model"):
            if isinstance(obj.get(wrapper), Mapping):
                obj = obj[wrapper]
    state = timm_to_backbone(_plain_state_dict(obj, path))
    backbone = model.encoder.backbone
    wanted = {k: v for k, v in backbone.state_dict().items() if not k.startswith("stem.")}
    missing = [k for k in wanted if k not in state]
    mismatched = [f"{k}: file {list(state[k].shape)} vs model {list(v.shape)}"
                  for k, v in wanted.items() if k in state and state[k].shape != v.shape]
    if missing or mismatched:
        raise CheckpointError(f"{path} is not a convnext_pico state dict: "
                              f"missing {_sample(missing)}; mismatched {_sample(mismatched)}")
    backbone.load_state_dict({k: state[k] for k in wanted}, strict=False)
    return sorted(wanted)
