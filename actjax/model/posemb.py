"""Fixed sinusoidal position tables, computed once in numpy and baked into programs as constants."""

from __future__ import annotations

import functools
import math

import numpy as np


@functools.lru_cache(maxsize=32)
def sine_table_1d(length: int, dim: int) -> np.ndarray:
    """(length, dim) float32 table, [sin, cos] interleaved, of the CVAE encoder's token positions.

    Entry (p, j) = sin/cos(p / 10000^(2*(j//2)/dim)): even j take sin, odd j cos
    (LeRobot's `create_sinusoidal_pos_embedding`, the original's `get_sinusoid_encoding_table`).
    """
    pos = np.arange(length, dtype=np.float64)[:, None]
    j = np.arange(dim)
    angle = pos / np.power(10000.0, 2 * (j // 2) / dim)
    table = np.where(j % 2 == 0, np.sin(angle), np.cos(angle)).astype(np.float32)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=32)
def sine_table_2d(height: int, width: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """(height*width, dim) float32 DETR sine embedding of a feature map, rows then columns.

    normalize=True, scale 2π: coordinates 1..H (1..W) are divided by (H + 1e-6) and multiplied by
    2π. The first dim/2 channels encode y, the last dim/2 encode x, each as interleaved
    [sin, cos] pairs with frequency temperature^(2*(i//2)/(dim/2)).
    """
    if dim % 4:
        raise ValueError(f"2D sine embedding needs dim divisible by 4, got {dim}")
    feats = dim // 2
    eps, scale = 1e-6, 2 * math.pi
    y = np.arange(1, height + 1, dtype=np.float32) / (height + eps) * scale
    x = np.arange(1, width + 1, dtype=np.float32) / (width + eps) * scale
    i = np.arange(feats, dtype=np.float32)
    freq = np.power(np.float32(temperature), 2 * (i // 2) / feats).astype(np.float32)

    def encode(coord):  # (n,) -> (n, feats) with [sin, cos] interleaved
        a = coord[:, None] / freq
        return np.stack([np.sin(a[:, 0::2]), np.cos(a[:, 1::2])], axis=-1).reshape(len(coord), feats)

    pos_y = np.broadcast_to(encode(y)[:, None, :], (height, width, feats))
    pos_x = np.broadcast_to(encode(x)[None, :, :], (height, width, feats))
    table = np.concatenate([pos_y, pos_x], axis=-1).reshape(height * width, dim).astype(np.float32)
    table.setflags(write=False)
    return table
