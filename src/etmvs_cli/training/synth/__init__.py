"""Synthetic multi-view training data with exact depth, rendered by open3d's CPU ray caster."""

from etmvs_cli.training.synth.generate import SceneSummary, SynthOptions, generate

__all__ = ["SceneSummary", "SynthOptions", "generate"]
