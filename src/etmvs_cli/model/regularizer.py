"""Cost-volume regulariser: a 3-level 3D U-Net that is 2D in space and keeps the depth axis (section 5).

    in_block (1,3,3) G -> 8          ---------------------------------------------+
    down1 (1,3,3) s(1,2,2) -> 16, block1 3x3x3 16   -----------------------+      |
    down2 (1,3,3) s(1,2,2) -> 32, block2 3x3x3 32   --------------+        |      |
    down3 (1,3,3) s(1,2,2) -> 64, block3 3x3x3 64                 |        |      |
    up2 transposed -> 32  + block2 ------------------------------+        |      |
    up1 transposed -> 16  + block1 ---------------------------------------+      |
    up0 transposed ->  8  + in_block --------------------------------------------+
    probability 1x1x1 8 -> 1 (with bias)

H and W must therefore be multiples of 8 at the stage's resolution.

At inference on the CPU the convolutions run with a bounded workspace (see
:func:`conv3d_bounded` and :meth:`UpConvBnReLU3d._transposed_conv`), and the skip connections are
added in place.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

BASE_CHANNELS = 8
_PLANAR = (1, 3, 3)
_PLANAR_PADDING = (0, 1, 1)
_PLANAR_STRIDE = (1, 2, 2)


#: PyTorch's unfold-and-GEMM 3D convolution ("slow_conv3d"), used only where oneDNN is not
#: built in, unfolds its whole input into a (C_in * k, D' * H' * W') column buffer (0.5 GB for
#: stage 4 at 1152 x 832). Above this many bytes of columns, :func:`conv3d_bounded` convolves
#: slabs of output planes / rows instead.
COLUMN_BUDGET_BYTES = 96 << 20
#: oneDNN planar convolutions on inputs larger than this run in slabs of about this size
#: (oneDNN's plain-layout path reorders whole tensors, 3-4x the output).
SLAB_BYTES = 48 << 20


def _uses_unfold_kernel(x: Tensor, conv: nn.Conv3d) -> bool:
    """Whether ``F.conv3d`` would run PyTorch's unfold-and-GEMM CPU kernel for this input."""
    select = getattr(torch._C, "_select_conv_backend", None)
    backend = getattr(getattr(torch._C, "_ConvBackend", None), "Slow3d", None)
    if select is None or backend is None or x.device.type != "cpu" or x.dtype != torch.float32:
        return False
    try:
        chosen = select(x, conv.weight, conv.bias, list(conv.stride), list(conv.padding), list(conv.dilation),
                        False, [0, 0, 0], conv.groups, None)
    except (RuntimeError, TypeError):
        return False
    return chosen == backend


def conv3d_bounded(x: Tensor, conv: nn.Conv3d) -> Tensor:
    """``conv(x)`` with a bounded workspace and the fastest CPU kernel, at inference on the CPU.

    - A 1x1x1 convolution is a matrix product over the channels (no layout reorder, no slabs).
    - Otherwise oneDNN runs it (``mkldnn_convolution``), also for the shapes where PyTorch
      would pick its unfold-and-GEMM kernel (3x slower there); a convolution whose kernel is
      one plane deep (the (1, 3, 3) ones) runs on slabs of at most ``SLAB_BYTES`` of input
      planes, since each output plane only sees its own input plane.
    - Where oneDNN is not built in, PyTorch's unfold-and-GEMM kernel with at most
      ``COLUMN_BUDGET_BYTES`` of columns (slabs of output planes / rows).

    Each output is the same dot product in every case; the kernels sum it in different orders,
    so results move by float rounding from ``conv(x)``.

    Args:
        x: (B, C_in, D, H, W).

    Returns:
        (B, C_out, D', H', W'); with autograd enabled, ``conv(x)`` itself.
    """
    if torch.is_grad_enabled() or x.device.type != "cpu" or conv.groups != 1 or tuple(conv.dilation) != (1, 1, 1):
        return conv(x)
    if tuple(conv.kernel_size) == (1, 1, 1) and tuple(conv.stride) == (1, 1, 1) and tuple(conv.padding) == (0, 0, 0):
        return _channel_product(x, conv)
    if x.dtype == torch.float32 and torch.backends.mkldnn.is_available():
        return _onednn_conv(x, conv)
    if _uses_unfold_kernel(x, conv):
        return _unfold_conv_in_slabs(x, conv)
    return conv(x)


def _channel_product(x: Tensor, conv: nn.Conv3d) -> Tensor:
    """A 1x1x1 convolution as ``W @ x`` over the channel axis: (B, C_in, D, H, W) -> (B, C_out, D, H, W)."""
    batch, channels = x.shape[:2]
    weight = conv.weight.reshape(conv.out_channels, channels)
    out = torch.matmul(weight, x.reshape(batch, channels, -1))
    if conv.bias is not None:
        out += conv.bias.reshape(1, -1, 1)
    return out.reshape((batch, conv.out_channels) + tuple(x.shape[2:]))


def _onednn_conv(x: Tensor, conv: nn.Conv3d) -> Tensor:
    """``conv(x)`` by oneDNN; planar kernels (depth 1, no depth stride or padding) in slabs of input planes."""
    def run(part: Tensor) -> Tensor:
        return torch.ops.aten.mkldnn_convolution(part, conv.weight, conv.bias, list(conv.padding),
                                                 list(conv.stride), list(conv.dilation), conv.groups)

    planar = conv.kernel_size[0] == 1 and conv.stride[0] == 1 and conv.padding[0] == 0
    plane_bytes = x.element_size() * x.shape[0] * x.shape[1] * x.shape[3] * x.shape[4]
    planes = max(1, SLAB_BYTES // plane_bytes)
    if not planar or planes >= x.shape[2]:
        return run(x)
    out = None
    for first in range(0, x.shape[2], planes):
        part = run(x[:, :, first:first + planes])
        if out is None:
            out = part.new_empty(part.shape[:2] + (x.shape[2],) + part.shape[3:])
        out[:, :, first:first + planes] = part
    return out


def _unfold_conv_in_slabs(x: Tensor, conv: nn.Conv3d) -> Tensor:
    """``conv(x)`` by PyTorch's unfold-and-GEMM kernel, on slabs of at most ``COLUMN_BUDGET_BYTES`` of columns."""
    k_d, k_h, k_w = conv.kernel_size
    s_d, s_h, _ = conv.stride
    p_d, p_h, p_w = conv.padding
    batch, channels, depth, height, width = x.shape
    out_d = (depth + 2 * p_d - k_d) // s_d + 1
    out_h = (height + 2 * p_h - k_h) // s_h + 1
    out_w = (width + 2 * p_w - k_w) // conv.stride[2] + 1
    row_bytes = x.element_size() * batch * channels * k_d * k_h * k_w * out_w
    if row_bytes * out_h * out_d <= COLUMN_BUDGET_BYTES:
        return conv(x)
    rows = max(1, COLUMN_BUDGET_BYTES // row_bytes)
    planes, rows = (max(1, rows // out_h), out_h) if rows >= out_h else (1, rows)
    padded = F.pad(x, (0, 0, p_h, p_h, p_d, p_d))
    out = x.new_empty((batch, conv.out_channels, out_d, out_h, out_w))
    for plane in range(0, out_d, planes):
        plane_end = min(out_d, plane + planes)
        for row in range(0, out_h, rows):
            row_end = min(out_h, row + rows)
            slab = padded[:, :, plane * s_d:(plane_end - 1) * s_d + k_d, row * s_h:(row_end - 1) * s_h + k_h]
            out[:, :, plane:plane_end, row:row_end] = F.conv3d(slab, conv.weight, conv.bias, conv.stride, (0, 0, p_w))
    return out


class ConvBnReLU3d(nn.Module):
    """Conv3d (no bias) + BatchNorm3d + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, stride=1, padding=1):
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, D, H, W) -> (B, C_out, D, H', W')."""
        return F.relu(self.bn(conv3d_bounded(x, self.conv)), inplace=True)


class UpConvBnReLU3d(nn.Module):
    """ConvTranspose3d (no bias) + BatchNorm3d + ReLU that doubles H and W: kernel (1,3,3) and
    stride (1,2,2), or with ``volumetric`` kernel 3x3x3 and stride 2, doubling D too."""

    def __init__(self, in_channels: int, out_channels: int, volumetric: bool = False):
        super().__init__()
        kernel, stride, padding, output_padding = ((3, 2, 1, 1) if volumetric
                                                   else (_PLANAR, _PLANAR_STRIDE, _PLANAR_PADDING, (0, 1, 1)))
        self.conv = nn.ConvTranspose3d(in_channels, out_channels, kernel, stride=stride, padding=padding,
                                       output_padding=output_padding, bias=False)
        self.bn = nn.BatchNorm3d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C_in, D, h, w) -> (B, C_out, D, 2h, 2w), or (B, C_out, 2D, 2h, 2w) when volumetric."""
        return F.relu(self.bn(self._transposed_conv(x)), inplace=True)

    def _transposed_conv(self, x: Tensor) -> Tensor:
        """``self.conv(x)``; at inference on the CPU, as 2D transposed convolutions of the depth planes.

        The kernel is one plane deep, so each output plane only sees its own input plane: each
        plane goes through ``conv_transpose2d`` channels-last, where oneDNN runs it (PyTorch's own
        3D kernel, which the 3D call picks on the CPU, is 3-4x slower on these shapes), into its
        place in the output. One plane per call, so that the kernel, and with it the rounding,
        does not depend on how many planes there are. Each output sums the same taps.
        """
        if torch.is_grad_enabled() or x.device.type != "cpu" or self.conv.kernel_size[0] != 1:
            return self.conv(x)
        conv = self.conv
        batch, _, depth, height, width = x.shape
        out = x.new_empty((batch, conv.out_channels, depth, 2 * height, 2 * width))
        for plane in range(depth):
            out[:, :, plane] = F.conv_transpose2d(
                x[:, :, plane].contiguous(memory_format=torch.channels_last), conv.weight[:, :, 0], conv.bias,
                stride=conv.stride[1:], padding=conv.padding[1:], output_padding=conv.output_padding[1:])
        return out


class CostRegularizer(nn.Module):
    """Regularises a (B, G, D, H, W) cost volume into (B, D, H, W) logits over the hypotheses.

    ET-MVSNet's U-Net (the module doc); with ``volumetric``, CasMVSNet's (Gu et al., CVPR 2020):
    the same levels and skips, but every convolution 3x3x3, the down and up steps halving and
    doubling D as well as H and W, and a 3x3x3 probability head without bias (D, H and W must
    then be multiples of 8).
    """

    def __init__(self, in_channels: int, base_channels: int = BASE_CHANNELS, volumetric: bool = False):
        super().__init__()
        c = base_channels
        planar = {} if volumetric else {"kernel_size": _PLANAR, "padding": _PLANAR_PADDING}
        down = {"stride": 2} if volumetric else {**planar, "stride": _PLANAR_STRIDE}
        self.in_block = ConvBnReLU3d(in_channels, c, **planar)
        self.down1 = ConvBnReLU3d(c, 2 * c, **down)
        self.block1 = ConvBnReLU3d(2 * c, 2 * c)
        self.down2 = ConvBnReLU3d(2 * c, 4 * c, **down)
        self.block2 = ConvBnReLU3d(4 * c, 4 * c)
        self.down3 = ConvBnReLU3d(4 * c, 8 * c, **down)
        self.block3 = ConvBnReLU3d(8 * c, 8 * c)
        self.up2 = UpConvBnReLU3d(8 * c, 4 * c, volumetric)
        self.up1 = UpConvBnReLU3d(4 * c, 2 * c, volumetric)
        self.up0 = UpConvBnReLU3d(2 * c, c, volumetric)
        self.probability = (nn.Conv3d(c, 1, 3, padding=1, bias=False) if volumetric
                            else nn.Conv3d(c, 1, 1, bias=True))

    def forward(self, cost: Tensor) -> Tensor:
        """(B, G, D, H, W) -> (B, D, H, W) logits."""
        level0 = self.in_block(cost)
        level1 = self.block1(self.down1(level0))
        level2 = self.block2(self.down2(level1))
        x = self.block3(self.down3(level2))
        if torch.is_grad_enabled():
            x = level2 + self.up2(x)
            x = level1 + self.up1(x)
            x = level0 + self.up0(x)
        else:  # skip connections added in place (same sums), each level freed once used
            x = self.up2(x).add_(level2)
            del level2
            x = self.up1(x).add_(level1)
            del level1
            x = self.up0(x).add_(level0)
            del level0
        return conv3d_bounded(x, self.probability).squeeze(1)
