"""Reprojection between depth maps: pixel -> 3D -> another view -> back.

Pure tensor functions, any device. Conventions (MVSNet): ``extrinsic`` is the 4 x 4
world-to-camera matrix, ``intrinsic`` the 3 x 3 camera matrix of the depth map's own resolution,
pixel ``(x, y)`` is column ``x``, row ``y`` with integer coordinates at pixel centres (no half-pixel
offset), and "depth" is the camera-space ``z``.

The central function, :func:`reproject_through_sources`, is the round trip of the
geometric-consistency check used by depth-map fusion: a reference pixel is lifted with its depth,
projected into each source view, the source depth map is sampled there (bilinear, zero outside,
the semantics of ``cv2.remap(..., INTER_LINEAR, BORDER_CONSTANT)`` with float weights), that source
point is lifted and projected back into the reference view. All sources of one reference view are
handled at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def camera_to_camera(extrinsic_from: Tensor, extrinsic_to: Tensor) -> Tensor:
    """The transform from camera ``from`` coordinates to camera ``to`` coordinates.

    ``extrinsic_from`` (..., 4, 4), ``extrinsic_to`` (..., 4, 4) world-to-camera, broadcast
    against each other -> (..., 4, 4) ``extrinsic_to @ inv(extrinsic_from)``, in their dtype.
    """
    return extrinsic_to @ torch.linalg.inv(extrinsic_from)


def pixel_to_grid(height: int, width: int, dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> Tensor:
    """(3, 3) matrix taking homogeneous pixel coordinates to ``grid_sample`` coordinates.

    ``align_corners=True`` convention: pixel 0 -> -1 and pixel ``width - 1`` -> +1 (likewise
    rows). A one-pixel side maps everything to 0 instead of dividing by zero.
    """
    sx = 2.0 / (width - 1) if width > 1 else 0.0
    sy = 2.0 / (height - 1) if height > 1 else 0.0
    return torch.tensor([[sx, 0.0, -1.0 if width > 1 else 0.0],
                         [0.0, sy, -1.0 if height > 1 else 0.0],
                         [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def pixels_to_world(pixels: Tensor, depth: Tensor, intrinsic: Tensor, extrinsic: Tensor) -> Tensor:
    """World points of pixels with known depth, the camera matrices folded into one.

    ``pixels`` (2, N), ``depth`` (N,), ``intrinsic`` (3, 3), ``extrinsic`` (4, 4) -> (3, N) in the
    dtype of ``depth``; the folded matrix is computed in float64.
    """
    to_world = torch.linalg.inv(extrinsic.to(torch.float64))
    linear = (to_world[:3, :3] @ torch.linalg.inv(intrinsic.to(torch.float64))).to(depth.dtype)
    scaled = torch.stack((pixels[0] * depth, pixels[1] * depth, depth))
    return torch.addmm(to_world[:3, 3:].to(depth.dtype), linear, scaled)


def sample_bilinear(maps: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Bilinear samples of single-channel ``maps`` (S, H, W) at pixels ``x``, ``y`` (S, N).

    Zero outside: a tap that falls off the map contributes 0 (so a sample within one pixel of
    the border blends with 0 and one further out is 0), like ``cv2.remap`` with ``INTER_LINEAR``
    and a constant zero border. Returns (S, N) in the dtype of ``maps``; a NaN coordinate gives
    NaN (``cv2.remap`` gives 0), which every consistency test rejects just the same.
    """
    height, width = maps.shape[-2:]
    to_grid = pixel_to_grid(height, width, dtype=x.dtype, device=x.device)
    grid = torch.stack((x * to_grid[0, 0] + to_grid[0, 2], y * to_grid[1, 1] + to_grid[1, 2]), dim=-1)
    return _grid_sample_zero(maps, grid)


def _grid_sample_zero(maps: Tensor, grid: Tensor) -> Tensor:
    """``maps`` (S, H, W), normalised ``grid`` (S, N, 2) (may be strided) -> (S, N) bilinear, zero padding."""
    sampled = F.grid_sample(maps[:, None], grid[:, None].to(maps.dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=True)
    return sampled.view(maps.shape[0], -1)


@dataclass(frozen=True)
class RoundTrip:
    """Reference pixels after the trip through each source view and back.

    ``homogeneous`` (3, S, N): ``(x z, y z, z)`` of where the source's surface point lands in the
    reference image, ``z`` its depth in the reference camera. A reference pixel whose projection
    misses a source (or meets zero depth there) comes back as the source camera's centre, as in
    the reference implementation, and fails any sensible consistency test.
    """

    homogeneous: Tensor

    @property
    def depth(self) -> Tensor:
        """(S, N) depth in the reference camera."""
        return self.homogeneous[2]

    @property
    def pixels(self) -> Tensor:
        """(2, S, N) x and y in the reference image."""
        return self.homogeneous[0:2] / self.homogeneous[2]

    @property
    def x(self) -> Tensor:
        return self.pixels[0]

    @property
    def y(self) -> Tensor:
        return self.pixels[1]


@dataclass(frozen=True)
class RoundTripCameras:
    """The per-source matrices of :func:`reproject_through_sources`, built once per reference view.

    ``forward`` (6 S, 4) acts on the homogeneous ``(x d, y d, d, 1)`` of a reference pixel; its
    rows, component-major (component k of source s is row ``k S + s``), give the homogeneous
    ``grid_sample`` coordinates of the pixel's projection into the source (3 components), then
    the back-projection matrix applied to those coordinates (3 components, see
    :func:`round_trip_cameras`). ``back_offset`` (3, S, 1).
    """

    forward: Tensor
    back_offset: Tensor

    @property
    def num_sources(self) -> int:
        return self.back_offset.shape[1]

    num_rows = 6


def round_trip_cameras(
    ref_intrinsic: Tensor,
    ref_extrinsic: Tensor,
    src_intrinsics: Tensor,
    src_extrinsics: Tensor,
    src_sizes: list[tuple[int, int]],
    dtype: torch.dtype = torch.float32,
) -> RoundTripCameras:
    """Fold every camera matrix of the round trip into two small per-source matrices.

    ``ref_intrinsic`` (3, 3), ``ref_extrinsic`` (4, 4), ``src_intrinsics`` (S, 3, 3),
    ``src_extrinsics`` (S, 4, 4), ``src_sizes`` S pairs (height, width) of the source depth maps.

    With ``p = (x d, y d, d)`` for a reference pixel (x, y) of depth d, ``T_rs`` the reference-
    to-source pose, ``G`` the source's pixel-to-grid matrix:

    - ``g = G K_s T_rs (inv(K_r) p, 1)``: homogeneous grid coordinates in the source, ``w = g[2]``.
    - the source point at sampled depth ``d_s`` is ``d_s inv(K_s) inv(G) g / w``; taken back to the
      reference camera and projected, its homogeneous pixel is ``o + B g * (d_s / w)`` with
      ``B = K_r R_sr inv(K_s) inv(G)`` and ``o = K_r t_sr``; its third component is the depth in
      the reference camera. ``B g`` is linear in ``p``, so it joins the forward matrix.

    Intrinsics are pinhole matrices with last row (0, 0, 1) (``ValueError`` otherwise), so that
    "depth" is the camera z of ``inv(K) (x d, y d, d)``.

    All camera products and inverses are taken in float64 (from the given values), and the folded
    matrices are cast to ``dtype`` for the per-pixel work.
    """
    device = src_intrinsics.device
    num_sources = src_intrinsics.shape[0]
    f64 = torch.float64
    last_row = torch.tensor([0.0, 0.0, 1.0], dtype=f64, device=device)
    if not (torch.equal(ref_intrinsic[2].to(f64), last_row) and (src_intrinsics[:, 2].to(f64) == last_row).all()):
        raise ValueError("intrinsic matrices must have the last row (0, 0, 1)")
    k_ref, e_ref = ref_intrinsic.to(f64), ref_extrinsic.to(f64)
    k_src, e_src = src_intrinsics.to(f64), src_extrinsics.to(f64)
    ref_to_src = camera_to_camera(e_ref[None], e_src)  # (S, 4, 4)
    src_to_ref = camera_to_camera(e_src, e_ref[None])  # (S, 4, 4)
    lift_ref = torch.linalg.inv(k_ref)  # (3, 3)
    lift_src = torch.linalg.inv(k_src)  # (S, 3, 3)
    grids = torch.stack([pixel_to_grid(h, w, device=device) for h, w in src_sizes])  # (S, 3, 3)

    to_grid = grids @ k_src  # (S, 3, 3)
    lifted = torch.zeros(4, 4, dtype=f64, device=device)  # (x d, y d, d, 1) -> (X, Y, Z, 1)
    lifted[:3, :3], lifted[3, 3] = lift_ref, 1.0
    forward = to_grid @ ref_to_src[:, :3, :] @ lifted  # (S, 3, 4)
    grid_to_ray = lift_src @ torch.linalg.inv(grids)  # (S, 3, 3): grid -> ray in the source camera
    back_rows = k_ref @ src_to_ref[:, :3, :3] @ grid_to_ray  # (S, 3, 3)
    back_off = k_ref @ src_to_ref[:, :3, 3:]  # (S, 3, 1)
    rows = torch.cat((forward, back_rows @ forward), dim=1)  # (S, 6, 4)
    return RoundTripCameras(
        forward=rows.transpose(0, 1).reshape(6 * num_sources, 4).to(dtype),
        back_offset=back_off.permute(1, 0, 2).to(dtype),
    )


def reproject_through_sources(
    ref_pixels: Tensor,
    ref_depth: Tensor,
    cameras: RoundTripCameras,
    src_depths: Tensor | list[Tensor],
) -> RoundTrip:
    """Round trip of reference pixels through every source depth map.

    ``ref_pixels`` (2, N) x, y; ``ref_depth`` (N,); ``cameras`` from :func:`round_trip_cameras`;
    ``src_depths`` the S source maps, as one (S, H, W) tensor or a list of (H_s, W_s) maps (sizes
    as given to :func:`round_trip_cameras`). Returns a :class:`RoundTrip` of (3, S, N).

    Work per pixel and source: one row of a small matrix product, one bilinear sample, a few
    divisions; every intermediate is planar (component-major), so nothing is interleaved.
    """
    num_sources = cameras.num_sources
    # (N, 4), used transposed: for a product with an inner size of 4, BLAS is much faster with
    # the pixel operand in this layout than with a (4, N) one
    lifted = torch.empty(ref_depth.shape[0], 4, dtype=ref_depth.dtype, device=ref_depth.device)
    torch.mul(ref_pixels[0], ref_depth, out=lifted[:, 0])
    torch.mul(ref_pixels[1], ref_depth, out=lifted[:, 1])
    lifted[:, 2] = ref_depth
    lifted[:, 3] = 1.0
    rows = torch.mm(cameras.forward, lifted.t()).view(cameras.num_rows, num_sources, -1)
    w = rows[2]
    # in place from here on: the intermediates stay in cache instead of new memory per step
    grid = rows[0:2].div_(w).permute(1, 2, 0)  # (S, N, 2), a strided view of (2, S, N)
    if isinstance(src_depths, Tensor):
        sampled = _grid_sample_zero(src_depths, grid)
    else:
        sampled = torch.cat([_grid_sample_zero(d[None], grid[s : s + 1]) for s, d in enumerate(src_depths)])
    back = rows[3:]
    torch.addcmul(cameras.back_offset, back, sampled.div_(w), out=back)  # (3, S, N)
    return RoundTrip(homogeneous=back)


def reprojection_errors(trip: RoundTrip, ref_pixels: Tensor, ref_depth: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel distance and relative depth difference of a round trip.

    ``trip`` of S sources and N pixels, ``ref_pixels`` (2, N), ``ref_depth`` (N,) -> ``dist`` (S, N)
    ``|reprojected pixel - pixel|`` and ``rel`` (S, N) ``|reprojected depth - depth| / depth``.
    """
    back = trip.homogeneous
    offset = torch.addcdiv(-ref_pixels[:, None, :], back[0:2], back[2])  # (2, S, N): x z / z - x, one pass
    dist = torch.mul(offset[0], offset[0]).addcmul_(offset[1], offset[1]).sqrt_()
    rel = (trip.depth - ref_depth).abs_().div_(ref_depth)
    return dist, rel
