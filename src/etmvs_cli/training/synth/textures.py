"""Procedural surface textures with natural-image statistics.

A texture is a colour field with a roughly ``1/f`` amplitude spectrum (the statistic natural
images share), over which opaque and translucent shapes are dropped at many scales (a
"dead leaves" picture, whose edges and occlusions are what image patches in real scenes look
like) and a few pen strokes are drawn. Every random choice comes from the generator passed in,
so one seed gives one texture, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from etmvs_cli.training.synth.photos import photo_texture


@dataclass(frozen=True)
class TextureStyle:
    """How scene textures are drawn: ``size`` pixels per side, and ``weak_share``, the share
    of surfaces given a weak, almost uniform texture (the hard case for stereo). ``photos``
    (image paths) and ``photo_share``: the share of surfaces textured with a crop of one of
    those photographs (:func:`etmvs_cli.training.synth.photos.photo_texture`) instead of a
    procedural texture."""

    size: int = 256
    weak_share: float = 0.2
    photos: tuple[str, ...] = ()
    photo_share: float = 0.5


def pink_noise(rng: np.random.Generator, size: int, exponent: float = 1.0) -> np.ndarray:
    """(size, size) float32 noise with amplitude ~ ``1 / f**exponent``, zero mean, unit std.

    It tiles seamlessly (it is built in the Fourier domain), so texture look-ups can wrap.
    """
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    radius = np.sqrt(fx * fx + fy * fy)
    radius[0, 0] = 1.0
    amplitude = radius ** (-exponent)
    amplitude[0, 0] = 0.0
    phase = rng.uniform(0.0, 2.0 * np.pi, amplitude.shape)
    magnitude = amplitude * rng.rayleigh(1.0, amplitude.shape)
    field = np.fft.irfft2(magnitude * np.exp(1j * phase), s=(size, size))
    field = (field - field.mean()) / (field.std() + 1e-12)
    return field.astype(np.float32)


def _random_colour(rng: np.random.Generator, base: np.ndarray, spread: float) -> np.ndarray:
    """A colour near ``base`` (3,) in [0, 1], or anywhere with probability 0.3."""
    if rng.random() < 0.3:
        return rng.uniform(0.05, 0.95, 3)
    return np.clip(base + rng.normal(0.0, spread, 3), 0.02, 0.98)


def _draw_shape(rng: np.random.Generator, canvas: np.ndarray, colour: np.ndarray, radius: float) -> None:
    """Draw one filled circle, ellipse, rectangle or polygon of about ``radius`` pixels."""
    size = canvas.shape[0]
    centre = rng.uniform(0, size, 2)
    kind = rng.integers(0, 4)
    col = tuple(float(c) for c in colour)
    if kind == 0:
        cv2.circle(canvas, (int(centre[0]), int(centre[1])), max(1, int(radius)), col, -1, cv2.LINE_AA)
    elif kind == 1:
        axes = (max(1, int(radius)), max(1, int(radius * rng.uniform(0.2, 1.0))))
        cv2.ellipse(canvas, (int(centre[0]), int(centre[1])), axes, float(rng.uniform(0, 180)), 0, 360, col, -1,
                    cv2.LINE_AA)
    else:
        count = 4 if kind == 2 else int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, count)) if kind == 3 else (
            np.arange(4) * np.pi / 2 + rng.uniform(0, np.pi / 2))
        radii = radius * (rng.uniform(0.4, 1.0, count) if kind == 3 else np.ones(count))
        points = centre + np.stack([np.cos(angles) * radii, np.sin(angles) * radii], axis=1)
        cv2.fillPoly(canvas, [np.round(points).astype(np.int32)], col, cv2.LINE_AA)


def _draw_stroke(rng: np.random.Generator, canvas: np.ndarray, colour: np.ndarray) -> None:
    """A pen stroke: a smooth random walk drawn as an anti-aliased polyline."""
    size = canvas.shape[0]
    steps = int(rng.integers(8, 40))
    heading = rng.uniform(0, 2 * np.pi)
    turn = np.cumsum(rng.normal(0.0, 0.35, steps))
    step = rng.uniform(0.005, 0.03) * size
    offsets = np.stack([np.cos(heading + turn), np.sin(heading + turn)], axis=1) * step
    points = rng.uniform(0, size, 2) + np.cumsum(offsets, axis=0)
    thickness = int(rng.integers(1, max(2, size // 64)))
    cv2.polylines(canvas, [np.round(points).astype(np.int32)], False, tuple(float(c) for c in colour), thickness,
                  cv2.LINE_AA)


def make_texture(rng: np.random.Generator, size: int = 256, strength: float | None = None,
                 weak_share: float = TextureStyle.weak_share) -> np.ndarray:
    """(size, size, 3) float32 albedo in [0.02, 0.98].

    ``strength`` in [0, 1] scales the contrast of everything over the base colour (0 gives an
    almost uniform, weakly textured surface, the hard case for stereo); when ``None`` it is
    drawn in [0.05, 0.3] with probability ``weak_share``, else in [0.3, 1].
    """
    if strength is None:
        strength = float(rng.choice([rng.uniform(0.05, 0.3), rng.uniform(0.3, 1.0)], p=[weak_share, 1 - weak_share]))
    base = rng.uniform(0.1, 0.9, 3)
    # Colour noise: three 1/f fields mixed by a random matrix, so the channels are correlated as
    # in natural images (mostly luminance, some chroma).
    fields = np.stack([pink_noise(rng, size, rng.uniform(0.8, 1.6)) for _ in range(3)], axis=-1)
    mixing = 0.6 * np.eye(3) + rng.normal(0.0, 0.25, (3, 3)) + 0.4
    colour_noise = fields @ mixing.T * rng.uniform(0.04, 0.15)
    texture = np.broadcast_to(base, (size, size, 3)) + strength * colour_noise
    texture = texture.astype(np.float32)

    # Dead leaves: shapes from large to small, some translucent.
    leaves = int(rng.integers(10, 120) * strength) + 1
    for radius in np.sort(size * 0.3 * rng.power(0.35, leaves))[::-1]:
        colour = _random_colour(rng, base, 0.25)
        alpha = 1.0 if rng.random() < 0.6 else rng.uniform(0.3, 0.8)
        layer = texture.copy()
        _draw_shape(rng, layer, colour, max(1.0, radius))
        if rng.random() < 0.3:  # a textured leaf, not a flat one
            layer += strength * 0.08 * pink_noise(rng, size, 1.2)[..., None]
        texture = texture + alpha * strength * (layer - texture)
    for _ in range(int(rng.integers(0, 25) * strength)):
        layer = texture.copy()
        _draw_stroke(rng, layer, _random_colour(rng, base, 0.4))
        texture = texture + strength * (layer - texture)
    return np.clip(texture, 0.02, 0.98).astype(np.float32)


def draw_texture(rng: np.random.Generator, style: TextureStyle) -> np.ndarray:
    """(size, size, 3) float32 albedo of one surface: a photographic texture with probability
    ``style.photo_share`` when ``style.photos`` is not empty, else a procedural one. Without
    photos no extra random number is drawn, so procedural data sets keep their bytes."""
    if style.photos and rng.random() < style.photo_share:
        return photo_texture(rng, style.photos, style.size, weak=bool(rng.random() < style.weak_share))
    return make_texture(rng, style.size, weak_share=style.weak_share)
