"""Which geometric rule to fuse a set of weights' depth maps with, measured against exact depth.

The dynamic check's DTU levels (level i: within i/2 px and log10(i)/1000 relative depth, i
witnesses) were set for DTU's 49-view scans, with ten close sources per view. With the few
sources of a small photo set almost no pixel finds enough witnesses that close, so fusion keeps
a small share of pixels that are nearly all right, and drops many that are right too. Which
levels keep the most right pixels depends on the weights (how their errors are spread), so,
as the confidence threshold (:mod:`etmvs_cli.training.calibration`), it is measured:

:func:`score_rules` fuses depth workspaces of held-out scenes with exact depth with each rule of
a grid (:data:`RULE_GRID`: the Tanks and Temples form of the check, level i within
``i * pixel_step`` px and ``i * relative_step``, witnesses counted from ``first_level``) and
counts the pixels each keeps and how many of those are within 1 % of the true depth;
:func:`choose_rule` takes the rule that keeps the most pixels at least as often right as the
DTU levels' (as many pixels as possible, no less precise). The chosen rule travels in the
weights' card (``"fusion_rule"``) and from there, through ``weights.json``, into fusion
(:meth:`etmvs_cli.fusion.FusionOptions.for_workspace`).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.depth_eval import DEPTH_SUFFIXES, read_depth_map, read_mask, resize_nearest, view_files
from etmvs_cli.fusion.fuse import DTU_DYNAMIC, FusionOptions, fuse_cloud
from etmvs_cli.weights.record import workspace_fusion_conf

#: The name of the DTU levels in a :func:`score_rules` table, the rule a chosen one must match.
DTU_RULE = "dtu"


def _grid() -> dict[str, dict]:
    rules = {DTU_RULE: dict(DTU_DYNAMIC)}
    for first_level in (1, 2, 3):
        for pixel_step in (0.25, 0.5, 1.0):
            for per_level in (2000, 1000, 500, 250):
                rules[f"from level {first_level}, {pixel_step:g} px and 1/{per_level} a level"] = {
                    "first_level": first_level, "pixel_step": pixel_step, "relative_step": 1.0 / per_level,
                    "keep_reference_above": None}
    return rules


#: Rules :func:`score_rules` compares by default: the DTU levels and 36 linear ones (the form and
#: the range of the authors' Tanks and Temples settings), as :class:`FusionOptions` fields.
RULE_GRID: dict[str, dict] = _grid()


@dataclass
class RuleScore:
    """Over the pixels with a true depth: how many there are (``valid``), how many fusion keeps
    (``kept``) and how many of those are within 1 % of the truth (``right``)."""

    valid: int = 0
    kept: int = 0
    right: int = 0

    @property
    def kept_share(self) -> float:
        return self.kept / max(self.valid, 1)

    @property
    def precision(self) -> float:
        """Share of the kept pixels within 1 %."""
        return self.right / max(self.kept, 1)

    def add(self, depth: np.ndarray, depth_gt: np.ndarray, kept: np.ndarray, tolerance: float = 0.01) -> None:
        """Count one view: its estimated ``depth``, true ``depth_gt`` (0 where unknown) and the
        ``kept`` mask of fusion, (H, W) each."""
        valid = depth_gt > 0
        kept = kept & valid
        self.valid += int(valid.sum())
        self.kept += int(kept.sum())
        self.right += int((kept & (np.abs(depth - depth_gt) <= tolerance * depth_gt)).sum())


def score_rules(workspaces: Sequence[tuple[Path, Path]], rules: dict[str, dict] | None = None,
                device: str = "cpu") -> dict[str, RuleScore]:
    """Fuse each of ``workspaces`` (``(depth workspace, folder of its true depth maps)`` pairs:
    the layout ``etmvs depth`` writes, and one ``.npy`` or ``.pfm`` per view) with each of
    ``rules`` (name -> dynamic-check fields, default :data:`RULE_GRID`) at the confidence
    threshold the workspace's weights recommend, and score what each keeps.

    A kept pixel counts as right when its own estimate is within 1 % of the truth; the fused
    point averages it with the sources that agree with it, so this is if anything strict.
    """
    rules = RULE_GRID if rules is None else rules
    scores = {name: RuleScore() for name in rules}
    for workspace, gt_dir in workspaces:
        workspace, truths = Path(workspace), view_files(gt_dir, DEPTH_SUFFIXES, "ground-truth depth")
        estimates = view_files(workspace / "depth_est", (".pfm",), "estimated depth")
        missing = sorted(set(estimates) - set(truths))
        if missing:
            raise InputError(f"no ground-truth depth map for view {missing[0]}", gt_dir)
        depths = {view: read_depth_map(path) for view, path in estimates.items()}
        gts = {view: resize_nearest(read_depth_map(truths[view]), *depth.shape) for view, depth in depths.items()}
        conf = workspace_fusion_conf(workspace)
        for name, settings in rules.items():
            options = FusionOptions(method="dynamic", conf=conf, device=device,
                                    normals="none", save_masks=True, follow_weights=False, **settings)
            with tempfile.TemporaryDirectory() as masks:
                fuse_cloud(workspace, options, mask_dir=Path(masks))
                for view, depth in depths.items():
                    scores[name].add(depth, gts[view], read_mask(Path(masks) / f"{view:08d}_final.png"))
    return scores


def choose_rule(scores: dict[str, RuleScore], baseline: str = DTU_RULE) -> str:
    """The rule of ``scores`` that keeps the most pixels among those whose kept pixels are
    within 1 % at least as often as ``baseline``'s (which qualifies itself)."""
    if baseline not in scores:
        raise InputError(f"the rules scored do not include the baseline {baseline!r}")
    floor = scores[baseline].precision
    fit = [name for name, score in scores.items() if score.precision >= floor - 1e-12]
    return max(fit, key=lambda name: (scores[name].kept, name == baseline))


def format_scores(scores: dict[str, RuleScore], chosen: str | None = None) -> str:
    """The table as text lines: rule, share of pixels kept, share of those within 1 %."""
    width = max(len(name) for name in scores)
    lines = [f"{'rule':<{width}}  {'kept':>6}  {'within 1%':>9}"]
    for name, score in scores.items():
        mark = "  <- chosen" if name == chosen else ""
        lines.append(f"{name:<{width}}  {score.kept_share:>6.4f}  {score.precision:>9.4f}{mark}")
    return "\n".join(lines)
