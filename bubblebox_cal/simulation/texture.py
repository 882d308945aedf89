"""Board textures for the renderer: a mip pyramid of `Board.image` whose square edges fall on texel edges.

Level 0 has `k0` texels per square (a power of two), level l has k0 / 2**l, each an exact 2x2 area average of
the one above, so the square grid stays aligned with texel boundaries at every level. The white margin is
`MARGIN_SQUARES` squares wide on every side (the board plate is the whole texture).
"""
from __future__ import annotations

import functools

import numpy as np

from bubblebox_cal.calibration.targets import Board

MARGIN_SQUARES = 0.5
MIN_TEXELS_PER_SQUARE = 4
MAX_TEXELS_PER_SQUARE = 512
MAX_TEXTURE_SIDE = 16384  # cv2.remap needs < 32767; this bounds memory (uint16)


@functools.lru_cache(maxsize=2)
def board_pyramid(board: Board, k0: int) -> tuple[tuple[np.ndarray, int], ...]:
    """((texture float32 in [0, 1], texels per square), ...) from k0 texels per square down to 4."""
    import cv2

    k0 = int(k0)
    img = board.image(px_per_square=k0, margin_squares=MARGIN_SQUARES).astype(np.float32) / 255.0
    levels = [(img, k0)]
    k = k0
    while k > MIN_TEXELS_PER_SQUARE:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
        k //= 2
        levels.append((img, k))
    return tuple(levels)


def texels_per_square_for(board: Board, samples_per_square: float) -> int:
    """The smallest power-of-two level-0 resolution that is at least as fine as the finest sampling."""
    k = MIN_TEXELS_PER_SQUARE
    want = min(max(samples_per_square, MIN_TEXELS_PER_SQUARE), MAX_TEXELS_PER_SQUARE)
    side = max(board.squares_x, board.squares_y) + 2 * MARGIN_SQUARES
    while k < want and 2 * k * side <= MAX_TEXTURE_SIDE:
        k *= 2
    return k


def board_extent(board: Board) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the board plate in the board frame (m), margin included."""
    s = board.square_size
    m = MARGIN_SQUARES * s
    w, h = board.size_m
    return -m, w + m, -m, h + m


def sample_trilinear(board: Board, k0: int, x: np.ndarray, y: np.ndarray, footprint: np.ndarray,
                     block: int = 1) -> np.ndarray:
    """Texture value in [0, 1] at board coordinates x, y (m, 2-D float arrays).

    `footprint` (m) is the sample spacing on the board, one value per `block` x `block` block of samples
    (per pixel when the samples are a pixel's sub-pixels). Trilinear mip-mapping: bilinear in the levels whose
    texel size brackets the footprint, blended linearly in log2. Points off the plate or NaN get the border
    value (callers mask them).
    """
    import cv2

    levels = board_pyramid(board, k0)
    s = board.square_size
    with np.errstate(divide="ignore", invalid="ignore"):
        lod = np.log2(np.maximum(footprint * (k0 / s), 1e-12))
    lod = np.nan_to_num(lod, nan=0.0, posinf=len(levels) - 1, neginf=0.0)
    lod = np.clip(lod, 0.0, len(levels) - 1.0).astype(np.float32)
    u0 = (x * np.float32(1.0 / s) + np.float32(MARGIN_SQUARES)).astype(np.float32)
    v0 = (y * np.float32(1.0 / s) + np.float32(MARGIN_SQUARES)).astype(np.float32)
    np.nan_to_num(u0, copy=False, nan=-1e3, posinf=-1e3, neginf=-1e3)
    np.nan_to_num(v0, copy=False, nan=-1e3, posinf=-1e3, neginf=-1e3)
    np.clip(u0, -1e3, 1e3, out=u0)
    np.clip(v0, -1e3, 1e3, out=v0)
    out = np.zeros(x.shape, np.float32)
    for level in range(int(np.floor(lod.min())), int(np.ceil(lod.max())) + 1):
        w = np.clip(1.0 - np.abs(lod - level), 0.0, 1.0)
        if not np.any(w > 0):
            continue
        tex, k = levels[level]
        vals = cv2.remap(tex, u0 * np.float32(k) - np.float32(0.5), v0 * np.float32(k) - np.float32(0.5),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if block > 1:
            w = np.repeat(np.repeat(w, block, axis=0), block, axis=1)
        out += w * vals
    return out
