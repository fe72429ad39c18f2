"""Writing a checkpoint to ship: the weights alone, in the authors' format, with a short card."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from etmvs_cli.errors import CheckpointError
from etmvs_cli.model import load_checkpoint, save_checkpoint
from etmvs_cli.model.checkpoint import read_checkpoint_file

#: A shipped checkpoint must stay this small (the weights are about 4.4 MB).
MAX_SHIPPED_BYTES = 5 * 1024 * 1024


def export_weights(source: str | Path, dest: str | Path, card: dict[str, Any]) -> Path:
    """Copy the model of checkpoint ``source`` to ``dest`` without optimiser state.

    ``dest`` holds ``{"epoch", "model", "etmvs": card}``: any code that reads the authors'
    checkpoints reads it. Training metadata of ``source`` (paths, random state) is dropped;
    ``card`` says what the weights are (data, recipe, steps, measured quality).
    """
    content = read_checkpoint_file(Path(source))
    model = load_checkpoint(content, origin=str(source))  # refuses non-finite tensors, naming the file
    return _save_shipped(dest, model, int(content.get("epoch", 0)), card)


def average_weights(sources: Sequence[str | Path], dest: str | Path, card: dict[str, Any]) -> Path:
    """Write the uniform average of the models of ``sources`` to ``dest``, as :func:`export_weights` does.

    Fine-tunes of one checkpoint (different data order, views or hypotheses) usually sit in one
    basin of the loss, and their average often generalises better than any one of them (a
    "model soup", Wortsman et al., ICML 2022); weights that do not share an ancestor do not
    average into anything useful, so check the result as any new weights are checked.
    Floating-point tensors, batch-norm statistics included, are averaged; integer buffers
    (batch-norm step counts) are taken from the first source. The epoch is the largest of the
    sources'.

    Raises:
        CheckpointError: no source, a source that is not an ET-MVSNet checkpoint or holds a
            non-finite tensor (named), or a result larger than :data:`MAX_SHIPPED_BYTES`.
    """
    if not sources:
        raise CheckpointError(f"{dest}: no checkpoints to average")
    total: dict[str, torch.Tensor] = {}
    epoch = 0
    for source in sources:
        content = read_checkpoint_file(Path(source))
        epoch = max(epoch, int(content.get("epoch", 0)))
        model = load_checkpoint(content, origin=str(source))
        for name, value in model.state_dict().items():
            if value.is_floating_point():
                total[name] = total.get(name, 0) + value.double()
            else:
                total.setdefault(name, value.clone())
    reference = model.state_dict()  # the last source's model receives the average
    model.load_state_dict({name: (value / len(sources)).to(reference[name].dtype) if value.is_floating_point() else value
                           for name, value in total.items()})
    return _save_shipped(dest, model, epoch, card)


def _save_shipped(dest: str | Path, model: torch.nn.Module, epoch: int, card: dict[str, Any]) -> Path:
    save_checkpoint(dest, model, epoch=epoch, etmvs=dict(card))
    size = Path(dest).stat().st_size
    if size > MAX_SHIPPED_BYTES:
        raise CheckpointError(f"{dest}: {size} bytes, more than the {MAX_SHIPPED_BYTES} allowed for shipped weights")
    return Path(dest)
