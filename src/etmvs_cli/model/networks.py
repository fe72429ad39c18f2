"""The depth networks by name: what ``--arch`` builds, and the input each takes."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from etmvs_cli.geometry.cameras import CASMVSNET_LAYOUT, ETMVSNET_LAYOUT, InputLayout

#: What the networks are called in ``--arch``, and in messages.
ARCHITECTURES = ("etmvsnet", "casmvsnet", "casmvsnet+et")
DISPLAY_NAMES = {"etmvsnet": "ET-MVSNet", "casmvsnet": "CasMVSNet", "casmvsnet+et": "CasMVSNet+ET"}


def build_network(architecture: str, ndepths: Sequence[int], depth_ratios: Sequence[float]) -> nn.Module:
    """An untrained network of ``architecture`` (one of :data:`ARCHITECTURES`) with these
    hypotheses per stage."""
    from etmvs_cli.model.casmvsnet import CasMVSNet
    from etmvs_cli.model.etmvsnet import ETMVSNet

    if architecture == "etmvsnet":
        return ETMVSNet(ndepths=ndepths, depth_ratios=depth_ratios)
    if architecture in ("casmvsnet", "casmvsnet+et"):
        return CasMVSNet(ndepths=ndepths, depth_ratios=depth_ratios, epipolar_transformer=architecture == "casmvsnet+et")
    raise ValueError(f"unknown architecture {architecture!r}")


def input_layout(architecture: str) -> InputLayout:
    """The input a network of ``architecture`` takes (size multiple, stage scales)."""
    return ETMVSNET_LAYOUT if architecture == "etmvsnet" else CASMVSNET_LAYOUT


def has_epipolar_transformer(architecture: str) -> bool:
    """Whether the network runs the Epipolar Transformer (on its first stage's grid)."""
    return architecture in ("etmvsnet", "casmvsnet+et")
