"""What the network reads: loader rasters made encoder-ready, the 2-D position encoding of the
feature map, and the ego history as features."""

from __future__ import annotations

import math

import torch

from tiwm_data.core.errors import ConfigError


def prepare_rasters(rasters: torch.Tensor, input_size_px: int, crop_px: int | None = None) -> torch.Tensor:
    """Turn loader rasters into encoder input: float32, cropped around the centre to `crop_px`
    (None: no crop), then max-pooled down to `input_size_px`.

    Max-pooling (not striding or averaging) keeps the {0, 1} rasters binary and keeps one-pixel
    features (stop lines, thin lane slivers, distant agents) that a stride would drop.

    Args:
        rasters: (..., C, H, W) uint8 or float with H = W a multiple of `input_size_px`; for
            example the loader's (B, 5, 6, 256, 256).
        input_size_px: target height = width.
        crop_px: side of the centred window kept before pooling (`ModelConfig.input_crop_px`).

    Returns:
        float32 (..., C, input_size_px, input_size_px) on the same device.

    Raises:
        ConfigError: the raster is not square, cannot be cropped evenly around its centre to
            `crop_px`, or its (cropped) size is not a multiple of `input_size_px`.
    """
    height, width = rasters.shape[-2:]
    if crop_px is not None and crop_px != height:
        if height != width or crop_px > height or (height - crop_px) % 2:
            raise ConfigError(f"rasters: {height}x{width} px cannot be cropped around the centre to {crop_px} px")
        start = (height - crop_px) // 2
        rasters = rasters[..., start:start + crop_px, start:start + crop_px]
        height = width = crop_px
    if height != width or height % input_size_px:
        raise ConfigError(
            f"rasters: {height}x{width} px cannot be max-pooled to {input_size_px} px "
            "(needs a square raster whose size is a multiple of input_size_px)"
        )
    factor = height // input_size_px
    # Non-overlapping max-pool as an elementwise maximum of the factor² strided sub-grids, done
    # in the input dtype before the float conversion: on uint8 rasters this is 5-8x faster on
    # CPU than F.max_pool2d on the converted floats (it never materialises the full-size float
    # tensor) and gives the same result.
    rows = rasters[..., 0::factor, :]
    for i in range(1, factor):
        rows = torch.maximum(rows, rasters[..., i::factor, :])
    pooled = rows[..., 0::factor]
    for j in range(1, factor):
        pooled = torch.maximum(pooled, rows[..., j::factor])
    return pooled.float()


def position_encoding_2d(d_model: int, height: int, width: int) -> torch.Tensor:
    """Fixed sinusoidal encoding of feature-map cells: (d_model, height, width).

    The first half of the channels encodes the row, the second the column, each as sin/cos pairs
    at d_model / 4 frequencies, geometric from half a cycle per map (monotone across it) to n / 2
    cycles (one per two cells, the finest a map of n cells resolves); DETR's per-axis layout with
    a ladder sized to the map rather than to 10,000 positions. Positions are cell centres in [0, 1).
    """
    quarter = d_model // 4

    def axis(n: int) -> torch.Tensor:  # (2 · quarter, n)
        exponent = torch.arange(quarter, dtype=torch.float64) / max(quarter - 1, 1)
        cycles = 0.5 * max(n, 1) ** exponent
        phase = 2 * math.pi * cycles[:, None] * ((torch.arange(n, dtype=torch.float64) + 0.5) / n)[None]
        return torch.cat([phase.sin(), phase.cos()])

    rows, cols = axis(height), axis(width)
    return torch.cat([rows[:, :, None].expand(-1, height, width), cols[:, None, :].expand(-1, height, width)]).float()


def history_features(history_poses: torch.Tensor) -> torch.Tensor:
    """(B, H, 3) ego-frame history poses -> (B, (H-1)·4) features x_m, y_m, sin, cos per frame.

    The last row (the pose at t, the frame's origin) is always zero and is dropped; the heading is
    given as sin/cos so that a turn through ±pi is continuous.
    """
    past = history_poses[:, :-1]
    heading = past[..., 2]
    return torch.stack([past[..., 0], past[..., 1], torch.sin(heading), torch.cos(heading)], dim=-1).flatten(1)
