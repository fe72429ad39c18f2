"""Checkpoints in the authors' format: ``{"epoch": e, "model": state_dict, ...}`` in their tensor names.

One table per architecture maps our module names onto the authors' (prefix for prefix):
``NAME_TABLE`` for ET-MVSNet, ``CASMVSNET_NAME_TABLE`` for CasMVSNet (alibaba/cascade-stereo's
names; CasMVSNet+ET's Epipolar Transformer is named as in ET-MVSNet). Everything else here goes
through them, so both code bases read each other's checkpoints.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from etmvs_cli.checks import check_state_dict_finite
from etmvs_cli.errors import CheckpointError
from etmvs_cli.io.atomic import atomic_path, write_failed
from etmvs_cli.model.casmvsnet import NUM_STAGES as CASMVSNET_STAGES
from etmvs_cli.model.casmvsnet import CasMVSNet
from etmvs_cli.model.etmvsnet import NUM_STAGES, ETMVSNet
from etmvs_cli.model.networks import DISPLAY_NAMES

_ET_LAYER = "feature.epipolar_encoder.encoder.layers.0."
_REGULARIZER_BLOCKS = (
    # ours, theirs (inside reg.{i})
    ("in_block.", "conv0."), ("down1.", "conv1."), ("block1.", "conv2."), ("down2.", "conv3."),
    ("block2.", "conv4."), ("down3.", "conv5."), ("block3.", "conv6."),
    ("up2.conv.", "conv7.0."), ("up2.bn.", "conv7.1."),
    ("up1.conv.", "conv9.0."), ("up1.bn.", "conv9.1."),
    ("up0.conv.", "conv11.0."), ("up0.bn.", "conv11.1."),
    ("probability.", "prob."),
)

#: (our prefix, the authors' prefix) for every tensor of the model, in the authors' order.
NAME_TABLE: tuple[tuple[str, str], ...] = (
    ("features.level0.", "feature.conv0."),
    ("features.level1.", "feature.conv1."),
    ("features.level2.", "feature.conv2."),
    ("features.level3.", "feature.conv3."),
    ("features.epipolar_transformer.attention_layer.self_attention.", _ET_LAYER + "iea."),
    ("features.epipolar_transformer.attention_layer.cross_attention.", _ET_LAYER + "cea."),
    ("features.epipolar_transformer.attention_layer.norm_self.", _ET_LAYER + "norm1."),
    ("features.epipolar_transformer.attention_layer.norm_cross.", _ET_LAYER + "norm2."),
    ("features.epipolar_transformer.attention_layer.norm_feedforward.", _ET_LAYER + "norm3."),
    ("features.epipolar_transformer.attention_layer.feedforward_in.", _ET_LAYER + "linear1."),
    ("features.epipolar_transformer.attention_layer.feedforward_out.", _ET_LAYER + "linear2."),
    ("features.lateral2.", "feature.inner1."),
    ("features.lateral1.", "feature.inner2."),
    ("features.lateral0.", "feature.inner3."),
    ("features.output3.", "feature.out1."),
    ("features.output2.", "feature.out2."),
    ("features.output1.", "feature.out3."),
    ("features.output0.", "feature.out4."),
    ("features.epipolar_transformer.local_augmentation.", "feature.la."),
    ("features.epipolar_transformer.residual.", "feature.res."),
) + tuple(
    (f"regularizers.{stage}.{ours}", f"reg.{stage}.{theirs}")
    for stage in range(NUM_STAGES) for ours, theirs in _REGULARIZER_BLOCKS
)


_CASMVSNET_REGULARIZER_BLOCKS = tuple(
    (ours, theirs) for ours, theirs in _REGULARIZER_BLOCKS if not ours.startswith("up")
) + (("up2.", "conv7."), ("up1.", "conv9."), ("up0.", "conv11."))

#: (our prefix, CasMVSNet's authors' prefix) for every tensor of :class:`CasMVSNet`.
CASMVSNET_NAME_TABLE: tuple[tuple[str, str], ...] = (
    ("features.level0.", "feature.conv0."),
    ("features.level1.", "feature.conv1."),
    ("features.level2.", "feature.conv2."),
    ("features.output2.", "feature.out1."),
    ("features.lateral1.", "feature.inner1."),
    ("features.lateral0.", "feature.inner2."),
    ("features.output1.", "feature.out2."),
    ("features.output0.", "feature.out3."),
) + tuple((ours, theirs) for ours, theirs in NAME_TABLE if ours.startswith("features.epipolar_transformer.")) + tuple(
    (f"regularizers.{stage}.{ours}", f"cost_regularization.{stage}.{theirs}")
    for stage in range(CASMVSNET_STAGES) for ours, theirs in _CASMVSNET_REGULARIZER_BLOCKS
)


def name_table(model: nn.Module) -> tuple[tuple[str, str], ...]:
    """The name table of ``model``'s architecture."""
    return CASMVSNET_NAME_TABLE if isinstance(model, CasMVSNet) else NAME_TABLE


def architecture_name(model: nn.Module) -> str:
    """``etmvsnet``, ``casmvsnet`` or ``casmvsnet+et``."""
    return model.architecture if isinstance(model, CasMVSNet) else "etmvsnet"


def detect_architecture(state_dict: Mapping[str, Tensor], origin: str = "checkpoint") -> str:
    """Which of :data:`etmvs_cli.model.networks.ARCHITECTURES` a state dict (the authors' names or ours) is for; raises
    :class:`CheckpointError` when it is none of them."""
    names = [name[len("module."):] if name.startswith("module.") else name for name in state_dict]
    epipolar = any("epipolar" in name for name in names)
    if any(name.startswith(("cost_regularization.", "regularizers.0.probability.weight")) for name in names) and \
            not any(name.startswith(("reg.", "feature.conv3.", "features.level3.")) for name in names):
        return "casmvsnet+et" if epipolar else "casmvsnet"
    if any(name.startswith(("reg.", "regularizers.")) for name in names):
        return "etmvsnet"
    raise CheckpointError(f"{origin}: the checkpoint is neither ET-MVSNet nor CasMVSNet (no cost regulariser "
                          f"tensors: {', '.join(names[:3])}{' ...' if len(names) > 3 else ''})")


def checkpoint_architecture(path: str | os.PathLike, content: Any = None) -> str:
    """The network the checkpoint file ``path`` holds (:func:`detect_architecture`); ``content``:
    what :func:`read_checkpoint_file` gave for it, when already read."""
    content = read_checkpoint_file(Path(path)) if content is None else content
    return detect_architecture(state_dict_of(content, str(path)), str(path))


def _lookup(name: str, direction: int, table: tuple[tuple[str, str], ...] = NAME_TABLE) -> tuple[int, str]:
    """(table row, renamed) for ``name``; direction 0: ours -> theirs, 1: theirs -> ours.

    A name that no prefix matches keeps its spelling and sorts last.
    """
    for row, pair in enumerate(table):
        source, target = pair[direction], pair[1 - direction]
        if name.startswith(source):
            return row, target + name[len(source):]
    return len(table), name


def _rename(name: str, direction: int, table: tuple[tuple[str, str], ...] = NAME_TABLE) -> str:
    return _lookup(name, direction, table)[1]


def to_reference_names(state_dict: Mapping[str, Tensor],
                       table: tuple[tuple[str, str], ...] = NAME_TABLE) -> dict[str, Tensor]:
    """Our state dict -> the authors' tensor names, in the authors' order."""
    renamed = [(_lookup(name, 0, table), position, value) for position, (name, value) in enumerate(state_dict.items())]
    renamed.sort(key=lambda item: (item[0][0], item[1]))
    return {name: value for (_, name), _, value in renamed}


def from_reference_names(state_dict: Mapping[str, Tensor],
                         table: tuple[tuple[str, str], ...] = NAME_TABLE) -> dict[str, Tensor]:
    """The authors' tensor names (with or without a ``module.`` prefix) -> ours; our own names pass through."""
    out = {}
    for name, value in state_dict.items():
        if name.startswith("module."):
            name = name[len("module."):]
        out[_rename(name, 1, table)] = value
    return out


def read_checkpoint_file(path: Path, map_location: Any = "cpu") -> Any:
    """What ``torch.load`` gives for ``path`` (tensors and containers only); :class:`CheckpointError`
    naming the file when it is missing or not such a checkpoint."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: not a plain PyTorch checkpoint (it holds objects other than "
                              f"tensors and containers, refused for safety): {exc}") from None
    except Exception as exc:  # a corrupt or foreign file can fail anywhere inside the unpickler
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({type(exc).__name__}: {exc})") from None


def state_dict_of(content: Any, origin: str) -> Mapping[str, Tensor]:
    """The model's tensors from a loaded checkpoint: ``{"model": sd}``, ``{"state_dict": sd}`` or ``sd``."""
    if isinstance(content, Mapping):
        for key in ("model", "state_dict"):
            inner = content.get(key)
            if isinstance(inner, Mapping):
                content = inner
                break
        if content and all(isinstance(k, str) and isinstance(v, Tensor) for k, v in content.items()):
            return content
    raise CheckpointError(f"{origin}: holds no model state dict (expected {{'model': state_dict}} "
                          f"or a plain state dict of tensors)")


def _format_names(label: str, names: list[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    more = f" ... ({len(names) - limit} more)" if len(names) > limit else ""
    return f"{label} ({len(names)}): {shown}{more}"


def check_fit(model: nn.Module, state_dict: Mapping[str, Tensor], origin: str) -> None:
    """Raise CheckpointError naming the missing, unexpected and mis-shaped tensors (authors' names)."""
    expected = model.state_dict()
    missing = [n for n in expected if n not in state_dict]
    unexpected = [n for n in state_dict if n not in expected]
    misshaped = [f"{n} {tuple(state_dict[n].shape)} != {tuple(expected[n].shape)}"
                 for n in expected if n in state_dict and state_dict[n].shape != expected[n].shape]
    if missing or unexpected or misshaped:
        table = name_table(model)
        theirs = {ours: _rename(ours, 0, table) for ours in list(expected) + list(state_dict)}
        parts = []
        if missing:
            parts.append(_format_names("missing", [theirs[n] for n in missing]))
        if unexpected:
            parts.append(_format_names("unexpected", [theirs[n] for n in unexpected]))
        if misshaped:
            parts.append(_format_names("mis-shaped", [_rename(m, 0, table) for m in misshaped]))
        raise CheckpointError(f"{origin}: the checkpoint does not fit {DISPLAY_NAMES[architecture_name(model)]}; "
                              + "; ".join(parts))


def load_checkpoint(path_or_state: str | os.PathLike | Mapping[str, Any], model: nn.Module | None = None,
                    map_location: Any = "cpu", origin: str | None = None) -> nn.Module:
    """A model with the weights of a checkpoint, in eval mode.

    Args:
        path_or_state: a checkpoint file, or what ``torch.load`` returned for one. Accepted are the
            authors' ``{"epoch", "model": state_dict, ...}``, ``{"state_dict": ...}`` and a bare
            state dict, in the authors' names or ours, with or without a ``module.`` prefix.
        model: the model to load into (:class:`ETMVSNet` or :class:`CasMVSNet`); None builds
            ``ETMVSNet()`` (the authors' configuration).
        map_location: passed to ``torch.load``.
        origin: what error messages name for an already loaded ``path_or_state`` (default
            "checkpoint"); a file is named by its path.

    Raises:
        CheckpointError: the file is missing or not a torch checkpoint, it is for another
            architecture (the message names it), or its tensors do not fit (the message lists
            missing / unexpected / mis-shaped tensors by the authors' names).
    """
    if isinstance(path_or_state, Mapping):
        origin, content = origin or "checkpoint", path_or_state
    else:
        origin = str(path_or_state)
        content = read_checkpoint_file(Path(path_or_state), map_location)
    stored = state_dict_of(content, origin)
    check_state_dict_finite(stored, origin)
    model = ETMVSNet() if model is None else model
    expected, found = architecture_name(model), detect_architecture(stored, origin)
    if found != expected:
        raise CheckpointError(f"{origin}: the checkpoint is for {DISPLAY_NAMES[found]}, not {DISPLAY_NAMES[expected]}"
                              f" (give --arch {found}, or leave --arch at auto)")
    state_dict = from_reference_names(stored, name_table(model))
    check_fit(model, state_dict, origin)
    model.load_state_dict(state_dict, strict=True)
    return model.eval()


def save_checkpoint(path: str | os.PathLike, model: nn.Module, **extra: Any) -> None:
    """Write ``{"epoch", "model": state_dict in the authors' names, **extra}`` atomically.

    ``epoch`` defaults to 0; other keywords (``optimizer=...``) are stored as given. A wrapped
    model (``DataParallel``) is unwrapped. Tensors are saved on the CPU.
    """
    module = model.module if isinstance(model, (nn.DataParallel, nn.parallel.DistributedDataParallel)) else model
    state = {name: value.detach().cpu() for name, value in module.state_dict().items()}
    content = {"epoch": extra.pop("epoch", 0), "model": to_reference_names(state, name_table(module)), **extra}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        try:
            torch.save(content, tmp)
        except RuntimeError:  # torch's zip writer reports a failed write (a full disk) this way
            raise write_failed(path) from None
