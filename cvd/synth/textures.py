"""Procedural textures (noise, stripes, tiles, gradients, near-plain) with mip maps."""

from __future__ import annotations

import cv2
import numpy as np

KINDS = ("noise", "stripes", "tiles", "gradient", "plain")


def _value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(size, size) tileable smooth noise in [0, 1] with ``cells`` features per side."""
    cell = size // cells
    grid = rng.random((cells, cells)).astype(np.float32)
    padded = np.pad(grid, 2, mode="wrap")
    up = cv2.resize(padded, ((cells + 4) * cell,) * 2, interpolation=cv2.INTER_CUBIC)
    return up[2 * cell : 2 * cell + size, 2 * cell : 2 * cell + size]


def _fractal_noise(rng: np.random.Generator, size: int, octaves: int = 6, persistence: float = 0.6) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = min(4 * 2**o, size // 2)
        amp = persistence**o
        out += amp * _value_noise(rng, size, cells)
        total += amp
    out /= total
    return (out - out.min()) / max(float(np.ptp(out)), 1e-6)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` colours; consecutive ones contrast so that textures stay visible."""
    c = 0.15 + 0.8 * rng.random((n, 3))
    c[1::2] = np.clip(1.1 - c[0::2][: len(c[1::2])] + rng.normal(0, 0.1, c[1::2].shape), 0.05, 1.0)
    return c.astype(np.float32)


def make_texture(kind: str, rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """An (size, size, 3) float32 RGB texture in [0, 1] that tiles."""
    c = _palette(rng, 3)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "noise":
        n = _fractal_noise(rng, size)
        m = _fractal_noise(rng, size, octaves=3)
        img = c[0] * n[..., None] + c[1] * (1 - n[..., None])
        img = img * (0.7 + 0.3 * m[..., None])
    elif kind == "stripes":
        periods = int(rng.integers(4, 24))
        diag = int(rng.integers(0, 3))
        phase = 2 * np.pi * periods * (x + diag * y)
        s = 0.5 + 0.5 * np.tanh(3.0 * np.sin(phase))
        n = _fractal_noise(rng, size, octaves=5)
        img = c[0] * s[..., None] + c[1] * (1 - s[..., None])
        img = img * (0.75 + 0.25 * n[..., None])
    elif kind == "tiles":
        tiles = int(rng.choice([4, 8, 16]))
        ty, tx = np.floor(y * tiles).astype(int), np.floor(x * tiles).astype(int)
        colours = _palette(rng, tiles * tiles).reshape(tiles, tiles, 3) * 0.5 + 0.5 * c[0]
        img = colours[ty % tiles, tx % tiles]
        fy, fx = y * tiles - ty, x * tiles - tx
        grout = (np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy)) < 0.04)[..., None]
        img = np.where(grout, c[2] * 0.4, img)
        img = img * (0.8 + 0.2 * _fractal_noise(rng, size)[..., None])
    elif kind == "gradient":
        g = 0.5 + 0.5 * np.sin(2 * np.pi * (x + rng.random())) * np.cos(2 * np.pi * (y + rng.random()))
        img = c[0] * g[..., None] + c[1] * (1 - g[..., None])
        img = img * (0.85 + 0.15 * _fractal_noise(rng, size)[..., None])
    elif kind == "plain":
        img = np.broadcast_to(c[0], (size, size, 3)) * (0.97 + 0.03 * _fractal_noise(rng, size, 3)[..., None])
    else:
        raise ValueError(f"unknown texture kind {kind!r}; choose from {KINDS}")
    if kind != "plain":  # detail at every scale, so that features and flow have something to lock on
        img = _add_blobs(rng, np.ascontiguousarray(img, np.float32))
        detail = _fractal_noise(rng, size, octaves=6, persistence=0.6)
        img = img * (0.7 + 0.3 * detail[..., None])
    return np.clip(img, 0, 1).astype(np.float32)


def _add_blobs(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Paint random discs and squares (2-40 texels) in contrasting colours."""
    size = img.shape[0]
    count = int(rng.uniform(0.5, 1.5) * size * size / 600)
    colours = _palette(rng, 8)
    for _ in range(count):
        r = int(np.exp(rng.uniform(np.log(1.5), np.log(20))))
        x, y = (int(v) for v in rng.integers(0, size, 2))
        c = tuple(float(v) for v in colours[rng.integers(8)] * rng.uniform(0.5, 1.0))
        if rng.random() < 0.7:
            cv2.circle(img, (x, y), r, c, -1, lineType=cv2.LINE_AA)
        else:
            cv2.rectangle(img, (x - r, y - r), (x + r, y + r), c, -1, lineType=cv2.LINE_AA)
    return img


def mip_pyramid(texture: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    """Level 0 is the texture; each next level halves the size (box-filtered)."""
    levels = [texture]
    while levels[-1].shape[0] > min_size:
        levels.append(cv2.resize(levels[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    return levels


def _bilinear_wrap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (S, S, 3) ``img`` at (N,) texel coordinates, wrapping around the edges."""
    S, n = img.shape[0], x.shape[0]
    rows = -(-n // 1024)  # remap wants a 2-D map under 32767 on each side
    maps = np.zeros((2, rows * 1024), np.float32)
    maps[0, :n] = np.mod(x, S) - 0.5
    maps[1, :n] = np.mod(y, S) - 0.5
    out = cv2.remap(img, maps[0].reshape(rows, 1024), maps[1].reshape(rows, 1024),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, 3)[:n]


def sample_mip(pyramid: list[np.ndarray], x: np.ndarray, y: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear lookup. ``x, y`` in level-0 texels, ``lod`` = log2(texels per pixel)."""
    top = len(pyramid) - 1
    lod = np.clip(lod, 0.0, top - 1e-4)
    base = np.floor(lod).astype(np.int64)
    out = np.empty((x.shape[0], 3), np.float32)
    for level in np.unique(base):
        m = base == level
        w = (lod[m] - level)[:, None]
        s0, s1 = 0.5**level, 0.5 ** (level + 1)
        a = _bilinear_wrap(pyramid[level], x[m] * s0, y[m] * s0)
        b = _bilinear_wrap(pyramid[level + 1], x[m] * s1, y[m] * s1)
        out[m] = a * (1 - w) + b * w
    return out
