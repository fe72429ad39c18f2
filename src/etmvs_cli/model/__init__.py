"""Depth networks: ET-MVSNet, CasMVSNet (and CasMVSNet+ET), their parts, and the authors' checkpoint format."""

from etmvs_cli.model.casmvsnet import CasMVSNet
from etmvs_cli.model.checkpoint import load_checkpoint, save_checkpoint
from etmvs_cli.model.etmvsnet import ETMVSNet, StageOutput

__all__ = ["CasMVSNet", "ETMVSNet", "StageOutput", "load_checkpoint", "save_checkpoint"]
