"""etmvs: photos to coloured point clouds and meshes with ET-MVSNet depth estimation."""

from etmvs_cli.geometry.epipolar import search_epipolar_pairs

__all__ = ["search_epipolar_pairs"]
__version__ = "0.1.0.dev0"
