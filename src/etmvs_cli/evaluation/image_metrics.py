"""PSNR and SSIM of a rendering against a photo, over the pixels a mask keeps, and the rendering
brought to the photo's exposure."""

from __future__ import annotations

import cv2
import numpy as np

#: SSIM's constants (Wang, Bovik, Sheikh and Simoncelli, IEEE TIP 2004) for 8-bit images
SSIM_C1 = (0.01 * 255) ** 2
SSIM_C2 = (0.03 * 255) ** 2
SSIM_SIGMA = 1.5


def masked_psnr(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> float:
    """(H, W, C) uint8 images, (H, W) bool -> PSNR in dB over the masked pixels (peak 255)."""
    diff = image[mask].astype(np.float64) - reference[mask].astype(np.float64)
    mse = float(np.mean(diff**2)) if diff.size else float("nan")
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def ssim_map(image: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) uint8 -> (H, W) SSIM (Gaussian window, sigma 1.5, channels averaged)."""
    x = image.astype(np.float64)
    y = reference.astype(np.float64)

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (11, 11), SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)

    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)) / ((mu_x**2 + mu_y**2 + SSIM_C1) * (var_x + var_y + SSIM_C2))
    return ssim.mean(axis=2) if ssim.ndim == 3 else ssim


def masked_ssim(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM over the masked pixels; pixels within the window of the mask's border are
    eroded away so that the black outside does not count."""
    inner = cv2.erode(mask.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
    values = ssim_map(image, reference)[inner]
    return float(values.mean()) if values.size else float("nan")


def exposure_matched(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 ``image`` times one gain per channel, the least-squares fit of ``image``
    to ``reference`` over the ``mask`` (H, W) pixels: a photo's exposure (shutter, gain, white
    balance) is its camera's choice, which no rendering of a surface can know."""
    rendered = image[mask].astype(np.float64)
    photo = reference[mask].astype(np.float64)
    gains = (rendered * photo).sum(axis=0) / np.maximum((rendered * rendered).sum(axis=0), 1e-12)
    return np.clip(image.astype(np.float64) * gains + 0.5, 0, 255).astype(np.uint8)
