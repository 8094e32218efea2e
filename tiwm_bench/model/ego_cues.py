"""Optional ego-motion parts, none in the paper: the training-only ego-motion head, the two-frame
raster motion token and the ego-status token of the labelled shortcut row."""

from __future__ import annotations

from typing import Final

import torch
from torch import nn

from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.inputs import history_features


class _EgoFeatureStatistics(nn.Module):
    """Buffers of the training split's mean and std of `history_features` (set by
    `TIWM.set_normalization`), for modules that read or predict z-scored ego features."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.num_features = (config.history_frames - 1) * 4
        self.register_buffer("feature_mean", torch.zeros(self.num_features))
        self.register_buffer("feature_std", torch.ones(self.num_features))

    def z_scored(self, history_poses: torch.Tensor) -> torch.Tensor:
        """(B, H, 3) -> (B, (H-1)·4) z-scored `history_features`."""
        return (history_features(history_poses) - self.feature_mean) / self.feature_std


class EgoMotionHead(_EgoFeatureStatistics):
    """Training-only read-out of the ego's past poses from the belief T_t (not in the paper).

    Why: frames are ego-centred, so the ego's speed exists in the rasters only as the shift of the
    map between frames. The trajectory loss rewards reading it only through the winner-take-all
    mode and the mode weights: with K modes spread over speeds, some mode is close whatever the
    speed, and the encoder is never made to read it precisely (measured: a ridge probe of T_t
    under-reads speeds above 12 m/s by 3 m/s). This head asks T_t for the past poses directly.
    Measured on the cpu profile it did not help (docs/results.md, scripts/investigations/ablate_speed_cues.py).

    Shapes: belief (B, N, D) -> (B, (F-1)·4) predicted z-scored `history_features`.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.mlp = nn.Sequential(nn.Linear(config.num_tokens * config.d_model, config.d_model), nn.ReLU(inplace=True),
                                 nn.Linear(config.d_model, self.num_features))

    def forward(self, belief: torch.Tensor) -> torch.Tensor:
        predicted: torch.Tensor = self.mlp(belief.flatten(1))
        return predicted


#: tiwm6 channels of the static map (LANE, INTERSECTION, STOP_LINE, CROSSWALK): in ego-centred
#: frames their shift between two frames is the ego's own motion.
MAP_CHANNELS: Final[slice] = slice(2, 6)


class RasterMotionEncoder(nn.Module):
    """One D-wide token from the last two history frames (not in the paper).

    Why: frames are ego-centred, so the ego's speed is in the rasters only as the shift of the map
    between frames; the paper's per-frame encoder must find it by comparing token positions across
    frames, and measured, it does not (its speed probe errs 1.1-1.5 m/s near junctions, where a
    registration of the two frames reads the speed to 0.2 m/s: scripts/investigations/speed_readout.py,
    scripts/investigations/raster_odometry.py). Here a CNN sees both frames' map channels and their difference at
    pixel level, where a shifted stop line is a band as wide as the ego's travel. Measured on the
    cpu profile it did not help either (docs/results.md, scripts/investigations/ablate_speed_cues.py).

    Shapes: previous, current (B, C, S, S) float frames t - 0.5 s and t -> (B, D).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        channels = 3 * (MAP_CHANNELS.stop - MAP_CHANNELS.start)
        widths = (16, 32, 64, 64)
        layers: list[nn.Module] = []
        for index, width in enumerate(widths):
            layers += [nn.Conv2d(channels, width, 5 if index == 0 else 3, stride=2, padding=2 if index == 0 else 1,
                                 bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True)]
            channels = width
        self.convs = nn.Sequential(*layers)
        # mean and max over the map: how much moved and how far
        self.out = nn.Linear(2 * channels, config.d_model)

    def forward(self, previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        a, b = previous[:, MAP_CHANNELS], current[:, MAP_CHANNELS]
        features = self.convs(torch.cat([a, b, b - a], dim=1))
        token: torch.Tensor = self.out(torch.cat([features.mean(dim=(2, 3)), features.amax(dim=(2, 3))], dim=1))
        return token


class EgoStatusEncoder(_EgoFeatureStatistics):
    """The ego's past poses (t-1.5 … t-0.5 s in the ego frame at t) as one D-wide token, for the
    "ego status" shortcut row (not in the paper). Features are z-scored with training-split
    statistics (buffers set by `TIWM.set_normalization`).

    Shapes: history_poses (B, H, 3) -> (B, D).
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.mlp = nn.Sequential(nn.Linear(self.num_features, config.d_model), nn.ReLU(inplace=True),
                                 nn.Linear(config.d_model, config.d_model))

    def forward(self, history_poses: torch.Tensor) -> torch.Tensor:
        token: torch.Tensor = self.mlp(self.z_scored(history_poses))
        return token
