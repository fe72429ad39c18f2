"""ET-MVSNet depth estimation: the network, its parts, and the authors' checkpoint format."""

from etmvs_cli.model.checkpoint import load_checkpoint, save_checkpoint
from etmvs_cli.model.etmvsnet import ETMVSNet, StageOutput

__all__ = ["ETMVSNet", "StageOutput", "load_checkpoint", "save_checkpoint"]
