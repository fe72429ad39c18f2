"""Which weights made a depth workspace, and the settings their card recommends.

A card (the ``"etmvs"`` entry of a checkpoint we export) may recommend four things:

- ``"hypotheses"``: ``{"ndepths": [4 ints], "depth_ratios": [4 numbers]}``, the depth
  hypotheses per cascade stage the weights were measured with; ``etmvs depth`` runs them when
  no ``--ndepths`` / ``--depth-ratios`` is given, weights without one (the authors') get the
  authors' DTU setting;
- ``"fusion_conf"``: the confidence threshold chosen from the weights' calibration
  (:mod:`etmvs_cli.training.calibration`); fusion reads it when no ``--conf`` is given, weights
  without one keep the method's DTU preset;
- ``"fusion_rule"``: the dynamic check's levels, ``{"first_level", "pixel_step",
  "relative_step", "keep_reference_above"}`` (:class:`etmvs_cli.fusion.dynamic.DynamicCheck`),
  chosen on held-out scenes with exact depth (:mod:`etmvs_cli.fusion.calibration`); fusion
  uses it in place of the DTU levels unless told otherwise;
- ``"input_scale"``: ``{"long_side": int, "at_most": number, "max_views": int or null}``:
  photos whose longer side is shorter than ``long_side`` pixels are enlarged to it before the
  network, by at most ``at_most``, in estimates of at most ``max_views`` views
  (:class:`etmvs_cli.geometry.cameras.InputScale`); ``etmvs depth`` does so unless
  ``--input-scale`` is given; weights without one see the photos at their size.

``etmvs depth`` writes ``weights.json`` beside its depth maps: the checkpoint, the name on its
card, the hypotheses the maps were made with and the recommended fusion threshold and rule.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from etmvs_cli.errors import CheckpointError, InputError
from etmvs_cli.geometry.cameras import InputScale
from etmvs_cli.io.atomic import write_text_atomic
from etmvs_cli.model import casmvsnet
from etmvs_cli.model.etmvsnet import AUTHORS_DEPTH_RATIOS, AUTHORS_NDEPTHS, NUM_STAGES

#: Cascade stages of each architecture (:data:`etmvs_cli.model.networks.ARCHITECTURES`).
ARCHITECTURE_STAGES = {"etmvsnet": NUM_STAGES, "casmvsnet": casmvsnet.NUM_STAGES, "casmvsnet+et": casmvsnet.NUM_STAGES}

#: The record ``etmvs depth`` writes beside its depth maps.
WEIGHTS_RECORD = "weights.json"


def checkpoint_fusion_conf(card: dict | None) -> float | None:
    """The fusion threshold a weights card recommends, or ``None`` (e.g. the authors' weights)."""
    value = (card or {}).get("fusion_conf")
    return float(value) if isinstance(value, (int, float)) else None


#: The dynamic-check settings a card's ``"fusion_rule"`` may give (all of them, ``null`` allowed
#: for the last two as :class:`~etmvs_cli.fusion.dynamic.DynamicCheck` takes them).
FUSION_RULE_KEYS = ("first_level", "pixel_step", "relative_step", "keep_reference_above")


def checkpoint_fusion_rule(card: dict | None, origin: str | Path = "checkpoint") -> dict | None:
    """The dynamic-check settings a weights card recommends (the :data:`FUSION_RULE_KEYS`, as
    :class:`etmvs_cli.fusion.FusionOptions` fields), or ``None`` when it names none;
    :class:`CheckpointError` naming ``origin`` when the entry is malformed."""
    from etmvs_cli.fusion.dynamic import DynamicCheck  # here: etmvs_cli.fusion imports this module

    entry = (card or {}).get("fusion_rule")
    if entry is None:
        return None
    if not isinstance(entry, dict) or set(entry) != set(FUSION_RULE_KEYS):
        raise CheckpointError(f"{origin}: the card's fusion_rule must give exactly {', '.join(FUSION_RULE_KEYS)}: "
                              f"{entry!r}")
    try:
        rule = {"first_level": int(entry["first_level"]), "pixel_step": float(entry["pixel_step"]),
                "relative_step": None if entry["relative_step"] is None else float(entry["relative_step"]),
                "keep_reference_above": (None if entry["keep_reference_above"] is None
                                         else float(entry["keep_reference_above"]))}
        DynamicCheck(**rule)
    except (TypeError, ValueError, InputError) as exc:
        raise CheckpointError(f"{origin}: the card's fusion_rule is not a dynamic check: {exc}") from exc
    return rule


@dataclass(frozen=True)
class Hypotheses:
    """Depth hypotheses per cascade stage (coarsest first) and the half-width of each refined
    search range, as :class:`etmvs_cli.model.ETMVSNet` takes them."""

    ndepths: tuple[int, ...] = AUTHORS_NDEPTHS
    depth_ratios: tuple[float, ...] = AUTHORS_DEPTH_RATIOS

    def record(self) -> dict:
        return {"ndepths": list(self.ndepths), "depth_ratios": list(self.depth_ratios)}

    @classmethod
    def authors(cls, architecture: str = "etmvsnet") -> Hypotheses:
        """The authors' DTU test setting of ``architecture`` (CasMVSNet's 48,32,8 / 4,2,1 for
        both CasMVSNet and CasMVSNet+ET)."""
        if architecture == "etmvsnet":
            return cls()
        return cls(casmvsnet.AUTHORS_NDEPTHS, casmvsnet.AUTHORS_DEPTH_RATIOS)


def hypotheses_problem(ndepths, depth_ratios, names: tuple[str, str] = ("--ndepths", "--depth-ratios"),
                       architecture: str = "etmvsnet") -> str | None:
    """What keeps per-stage ``ndepths`` / ``depth_ratios`` (either ``None``: not given, not
    checked) from running on ``architecture``: each needs a value per stage, at least 3
    hypotheses a stage (for CasMVSNet a multiple of 8) and positive ratios. ``names``: what the
    message calls the two. ``None`` when they fit."""
    stages = ARCHITECTURE_STAGES[architecture]
    network = "" if architecture == "etmvsnet" else f" for {architecture}"
    if ndepths is not None and (len(ndepths) != stages or min(ndepths) < 3):
        return f"{names[0]} needs {stages} values of at least 3{network}, got {list(ndepths)}"
    if ndepths is not None and architecture != "etmvsnet" and any(d % 8 for d in ndepths):
        return f"{names[0]} needs multiples of 8 for {architecture} (its regularisers halve them 3 times), " \
               f"got {list(ndepths)}"
    if depth_ratios is not None and (len(depth_ratios) != stages or min(depth_ratios) <= 0):
        return f"{names[1]} needs {stages} positive values{network}, got {list(depth_ratios)}"
    return None


def checkpoint_hypotheses(card: dict | None, origin: str | Path = "checkpoint",
                          architecture: str = "etmvsnet") -> Hypotheses | None:
    """The hypotheses a weights card recommends, or ``None`` when it names none;
    :class:`CheckpointError` naming ``origin`` when the entry is malformed or does not fit
    ``architecture``."""
    entry = (card or {}).get("hypotheses")
    if entry is None:
        return None
    try:
        ndepths = tuple(int(v) for v in entry["ndepths"])
        ratios = tuple(float(v) for v in entry["depth_ratios"])
    except (TypeError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{origin}: the card's hypotheses are not {{ndepths: [...], depth_ratios: [...]}}: "
                              f"{entry!r}") from exc
    problem = hypotheses_problem(ndepths, ratios, names=("ndepths", "depth_ratios"), architecture=architecture)
    if problem:
        raise CheckpointError(f"{origin}: the card's hypotheses do not fit the network: {problem}")
    return Hypotheses(ndepths, ratios)


def checkpoint_input_scale(card: dict | None, origin: str | Path = "checkpoint") -> InputScale | None:
    """How a weights card recommends enlarging small photos, or ``None`` when it says nothing;
    :class:`CheckpointError` naming ``origin`` when the entry is malformed."""
    entry = (card or {}).get("input_scale")
    if entry is None:
        return None
    try:
        long_side, at_most = int(entry["long_side"]), float(entry["at_most"])
        max_views = None if entry.get("max_views") is None else int(entry["max_views"])
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{origin}: the card's input_scale is not {{long_side: int, at_most: number, "
                              f"max_views: int or null}}: {entry!r}") from exc
    if long_side < 64 or not 1.0 <= at_most <= 4.0 or (max_views is not None and max_views < 2):
        raise CheckpointError(f"{origin}: the card's input_scale is out of range: {entry!r}")
    return InputScale(at_most, long_side, max_views)


def recommended_hypotheses(checkpoint: str | Path, architecture: str = "etmvsnet") -> Hypotheses:
    """What ``checkpoint`` (of ``architecture``) is run with by default: its card's hypotheses,
    else the authors'."""
    return checkpoint_hypotheses(read_card(checkpoint), checkpoint, architecture) or Hypotheses.authors(architecture)


def read_card(checkpoint: str | Path) -> dict:
    """The ``"etmvs"`` card of a checkpoint file (empty when it has none); :class:`CheckpointError`
    naming the file when it is not a checkpoint."""
    from etmvs_cli.model.checkpoint import read_checkpoint_file

    return card_of(read_checkpoint_file(Path(checkpoint)))


def card_of(content) -> dict:
    """The ``"etmvs"`` card of what ``torch.load`` gave for a checkpoint (empty when it has none)."""
    card = content.get("etmvs") if isinstance(content, dict) else None
    return card if isinstance(card, dict) else {}


def weights_record(checkpoint: str | Path, hypotheses: Hypotheses | None = None, card: dict | None = None,
                   architecture: str = "etmvsnet", input_scale: InputScale | None = None) -> dict:
    """What ``weights.json`` says of depth maps made by ``checkpoint``: the file, its card's
    name, the network's ``architecture``, the ``hypotheses`` and ``input_scale`` they were made
    with (default: what the card recommends) and its recommended fusion threshold and rule
    (``null`` when the card has none). ``card``: the checkpoint's card when already read. :class:`CheckpointError` when
    the card is malformed, so a run can fail before any output."""
    card = read_card(checkpoint) if card is None else card
    hypotheses = hypotheses or checkpoint_hypotheses(card, checkpoint, architecture) or Hypotheses.authors(architecture)
    scale = input_scale or checkpoint_input_scale(card, checkpoint) or InputScale()
    return {"weights": str(checkpoint), "name": card.get("name"), "architecture": architecture,
            "hypotheses": hypotheses.record(), "input_scale": asdict(scale),
            "fusion_conf": checkpoint_fusion_conf(card), "fusion_rule": checkpoint_fusion_rule(card, checkpoint)}


def write_weights_record(out_dir: str | Path, record: dict) -> Path:
    """Write ``out_dir/weights.json`` (a :func:`weights_record`)."""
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
