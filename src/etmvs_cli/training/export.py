"""Writing a checkpoint to ship: the weights alone, in the authors' format, with a short card."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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
    save_checkpoint(dest, model, epoch=int(content.get("epoch", 0)), etmvs=dict(card))
    size = Path(dest).stat().st_size
    if size > MAX_SHIPPED_BYTES:
        raise CheckpointError(f"{dest}: {size} bytes, more than the {MAX_SHIPPED_BYTES} allowed for shipped weights")
    return Path(dest)
