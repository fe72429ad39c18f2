"""From a Poisson mesh to a model people open: clean-up, decimation, a texture from the photos,
and the files (OBJ + MTL + PNG, binary glTF) that carry it.

- :mod:`~etmvs_cli.surface.raycast`: which face a camera's pixel (or a ray) sees.
- :mod:`~etmvs_cli.surface.clean`: leave out faces far from every fused point and small pieces.
- :mod:`~etmvs_cli.surface.texture`: per-face view selection, an atlas of photo patches.
- :mod:`~etmvs_cli.surface.export`: ``model.obj`` / ``.mtl`` / ``.png`` and ``model.glb``.
- :mod:`~etmvs_cli.surface.render`: a textured or vertex-coloured mesh seen from a camera.
"""
