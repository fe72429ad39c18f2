"""Which weights made a depth workspace, and the settings their card recommends.

A card (the ``"etmvs"`` entry of a checkpoint we export) may recommend two things:

- ``"hypotheses"``: ``{"ndepths": [4 ints], "depth_ratios": [4 numbers]}``, the depth
  hypotheses per cascade stage the weights were measured with; ``etmvs depth`` runs them when
  no ``--ndepths`` / ``--depth-ratios`` is given, weights without one (the authors') get the
  authors' DTU setting;
- ``"fusion_conf"``: the confidence threshold chosen from the weights' calibration
  (:mod:`etmvs_cli.training.calibration`); fusion reads it when no ``--conf`` is given, weights
  without one keep the method's DTU preset.

``etmvs depth`` writes ``weights.json`` beside its depth maps: the checkpoint, the name on its
card, the hypotheses the maps were made with and the recommended fusion threshold.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from etmvs_cli.errors import CheckpointError
from etmvs_cli.io.atomic import write_text_atomic
from etmvs_cli.model.etmvsnet import AUTHORS_DEPTH_RATIOS, AUTHORS_NDEPTHS, NUM_STAGES

#: The record ``etmvs depth`` writes beside its depth maps.
WEIGHTS_RECORD = "weights.json"


def checkpoint_fusion_conf(card: dict | None) -> float | None:
    """The fusion threshold a weights card recommends, or ``None`` (e.g. the authors' weights)."""
    value = (card or {}).get("fusion_conf")
    return float(value) if isinstance(value, (int, float)) else None


@dataclass(frozen=True)
class Hypotheses:
    """Depth hypotheses per cascade stage (coarsest first) and the half-width of each refined
    search range, as :class:`etmvs_cli.model.ETMVSNet` takes them."""

    ndepths: tuple[int, ...] = AUTHORS_NDEPTHS
    depth_ratios: tuple[float, ...] = AUTHORS_DEPTH_RATIOS

    def record(self) -> dict:
        return {"ndepths": list(self.ndepths), "depth_ratios": list(self.depth_ratios)}


def hypotheses_problem(ndepths, depth_ratios, names: tuple[str, str] = ("--ndepths", "--depth-ratios")) -> str | None:
    """What keeps per-stage ``ndepths`` / ``depth_ratios`` (either ``None``: not given, not
    checked) from running: each needs :data:`NUM_STAGES` values, at least 3 hypotheses a stage
    and positive ratios. ``names``: what the message calls the two. ``None`` when they fit."""
    if ndepths is not None and (len(ndepths) != NUM_STAGES or min(ndepths) < 3):
        return f"{names[0]} needs {NUM_STAGES} values of at least 3, got {list(ndepths)}"
    if depth_ratios is not None and (len(depth_ratios) != NUM_STAGES or min(depth_ratios) <= 0):
        return f"{names[1]} needs {NUM_STAGES} positive values, got {list(depth_ratios)}"
    return None


def checkpoint_hypotheses(card: dict | None, origin: str | Path = "checkpoint") -> Hypotheses | None:
    """The hypotheses a weights card recommends, or ``None`` when it names none;
    :class:`CheckpointError` naming ``origin`` when the entry is malformed."""
    entry = (card or {}).get("hypotheses")
    if entry is None:
        return None
    try:
        ndepths = tuple(int(v) for v in entry["ndepths"])
        ratios = tuple(float(v) for v in entry["depth_ratios"])
    except (TypeError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{origin}: the card's hypotheses are not {{ndepths: [...], depth_ratios: [...]}}: "
                              f"{entry!r}") from exc
    problem = hypotheses_problem(ndepths, ratios, names=("ndepths", "depth_ratios"))
    if problem:
        raise CheckpointError(f"{origin}: the card's hypotheses do not fit the network: {problem}")
    return Hypotheses(ndepths, ratios)


def recommended_hypotheses(checkpoint: str | Path) -> Hypotheses:
    """What ``checkpoint`` is run with by default: its card's hypotheses, else the authors'."""
    return checkpoint_hypotheses(read_card(checkpoint), checkpoint) or Hypotheses()


def read_card(checkpoint: str | Path) -> dict:
    """The ``"etmvs"`` card of a checkpoint file (empty when it has none); :class:`CheckpointError`
    naming the file when it is not a checkpoint."""
    from etmvs_cli.model.checkpoint import read_checkpoint_file

    content = read_checkpoint_file(Path(checkpoint))
    card = content.get("etmvs") if isinstance(content, dict) else None
    return card if isinstance(card, dict) else {}


def write_weights_record(out_dir: str | Path, checkpoint: str | Path, hypotheses: Hypotheses | None = None) -> Path:
    """Write ``out_dir/weights.json``: the checkpoint that made the depth maps, its card's name,
    the ``hypotheses`` they were made with (default: what the card recommends) and its
    recommended fusion threshold (``null`` when the card has none)."""
    card = read_card(checkpoint)
    hypotheses = hypotheses or checkpoint_hypotheses(card, checkpoint) or Hypotheses()
    record = {"weights": str(checkpoint), "name": card.get("name"), "hypotheses": hypotheses.record(),
              "fusion_conf": checkpoint_fusion_conf(card)}
    path = Path(out_dir) / WEIGHTS_RECORD
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path


def read_weights_record(workspace: str | Path) -> dict | None:
    """A depth workspace's ``weights.json``, or ``None`` where it has none or an unreadable one."""
    path = Path(workspace) / WEIGHTS_RECORD
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def workspace_fusion_conf(workspace: str | Path) -> float | None:
    """The fusion threshold recorded in a depth workspace's ``weights.json``, if any."""
    value = (read_weights_record(workspace) or {}).get("fusion_conf")
    return float(value) if isinstance(value, (int, float)) else None
