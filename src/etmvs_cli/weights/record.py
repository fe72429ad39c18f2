"""Which weights made a depth workspace, and the fusion threshold they recommend.

``etmvs depth`` writes ``weights.json`` beside its depth maps: the checkpoint, the name on its
card and the card's ``"fusion_conf"``, the confidence threshold chosen from the weights'
calibration (:mod:`etmvs_cli.training.calibration`). Fusion reads it when no ``--conf`` is
given; weights without one (the authors') keep the method's DTU preset.
"""

from __future__ import annotations

import json
from pathlib import Path

from etmvs_cli.io.atomic import write_text_atomic

#: The record ``etmvs depth`` writes beside its depth maps.
WEIGHTS_RECORD = "weights.json"


def checkpoint_fusion_conf(card: dict | None) -> float | None:
    """The fusion threshold a weights card recommends, or ``None`` (e.g. the authors' weights)."""
    value = (card or {}).get("fusion_conf")
    return float(value) if isinstance(value, (int, float)) else None


def read_card(checkpoint: str | Path) -> dict:
    """The ``"etmvs"`` card of a checkpoint file (empty when it has none); :class:`CheckpointError`
    naming the file when it is not a checkpoint."""
    from etmvs_cli.model.checkpoint import read_checkpoint_file

    content = read_checkpoint_file(Path(checkpoint))
    card = content.get("etmvs") if isinstance(content, dict) else None
    return card if isinstance(card, dict) else {}


def write_weights_record(out_dir: str | Path, checkpoint: str | Path) -> Path:
    """Write ``out_dir/weights.json``: the checkpoint that made the depth maps, its card's name
    and its recommended fusion threshold (``null`` when the card has none)."""
    card = read_card(checkpoint)
    record = {"weights": str(checkpoint), "name": card.get("name"), "fusion_conf": checkpoint_fusion_conf(card)}
    path = Path(out_dir) / WEIGHTS_RECORD
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path


def workspace_fusion_conf(workspace: str | Path) -> float | None:
    """The fusion threshold recorded in a depth workspace's ``weights.json``, if any."""
    path = Path(workspace) / WEIGHTS_RECORD
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text()).get("fusion_conf")
    except (OSError, ValueError, AttributeError):
        return None
    return float(value) if isinstance(value, (int, float)) else None
