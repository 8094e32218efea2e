"""The TIWM planner (paper §III): ResNet-18 → Sparse Token Learner → intent chain →
multi-modal trajectory predictor.

Data flow for a batch of B samples, F = 4 history frames (t-1.5 … t s), N = 16 tokens, D = 256:

    frames (B, F, 6, H, W) ──ResNet-18 + 1×1 conv──> X (B·F, D, H/32, W/32)
        ──token learner──> tokens (B, F, N, D)
    [tokens + temporal emb, Q + temporal emb] (B, (F+1)·N, D)
        ──TransformerEncoder, causal block mask──> belief T_t (B, N, D), intent I_{t+1} (B, N, D)
    predictor(context = T_t or [T_t; I_{t+1}])
        ──> trajectories (B, K, 6, 2) in metres (ego frame at t), mode_logits (B, K)

Choices the paper leaves open, made here (all in `ModelConfig`):
- The 1×1 projection to D has a bias and no norm/activation: X feeds both the token learner's
  attention CNN and the weighted sum, and the paper describes the projection as a plain map to D.
- Besides the temporal embedding (one vector per time slot, broadcast over the N tokens), each of
  the N token indices gets a learned embedding (`token_index_embedding`, default on). Self-attention
  is permutation-equivariant, and the intent loss pairs I_{t+1}[n] with T^gt_{t+1}[n] slot by slot,
  so query n needs to know which history tokens are "slot n" without inferring it from content.
- Mode weights come from the mean over N of the intent for the "future" variants, and of the
  belief for the "current" ones, so a current-token decoder reads T_t only (paper §IV-C: "decode
  from current tokens only").
- The predictor's context tokens carry a learned type embedding (belief / intent), so cross
  attention can tell the two halves of [T_t; I_{t+1}] apart.
- The decoding MLP outputs units of `output_scale_m` (5 m) rather than metres, so that AdamW at
  the paper's lr 1e-4 reaches the targets' 10-15 m scale quickly (see `ModelConfig`); or, with
  `target_normalization`, units of the training targets' per-step spread around their mean
  (trajectories = μ + σ · MLP(·), so a fresh model predicts about the mean training trajectory).
- `feature_position_encoding`: a fixed 2-D sinusoidal encoding added to X before the token
  learner, so that a token (a weighted mean of X) also says where its features lie.
- `mode_head`: "pooled" is the paper's w = softmax(W_m · pool(I_{t+1})); "query" scores each
  mode from its own fused query and its decoded points (as MTR-style heads do), so the weight
  sees the plan it ranks.
- `ego_status` (not in the paper, for the labelled shortcut row only): the ego's past poses
  enter the predictor as one more context token.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Final

import torch
import torch.nn.functional as F
from torch import nn

from tiwm_bench.resnet import ResNetEncoder
from tiwm_data.checks import is_int, is_number
from tiwm_data.errors import ConfigError

#: Mode-weight heads (see `ModelConfig.mode_head`).
MODE_HEADS: tuple[str, ...] = ("pooled", "query")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of one TIWM model. Frozen; validated on construction.

    Attributes:
        in_channels: raster channels (6: ego, agents, LANE, INTERSECTION, STOP_LINE, CROSSWALK).
        input_size_px: height = width of the frames the encoder sees (after `prepare_rasters`).
            Must be a multiple of the encoder stride (32 for four stages).
        input_crop_px: side, in the loader's pixels, of the window around the raster's centre (the
            ego) that is max-pooled to `input_size_px` (None: the whole raster). A crop keeps the
            raster's 0.5 m per pixel where pooling would coarsen it; the ego's motion between
            frames, which the encoder must read from the shift of the map, is then twice as many
            pixels.
        encoder_widths: ResNet stage widths; (64, 128, 256, 512) is ResNet-18.
        encoder_blocks: BasicBlocks per stage; (2, 2, 2, 2) is ResNet-18.
        d_model: token width D after the 1×1 projection.
        num_tokens: tokens N per frame and future queries N.
        token_learner_hidden: channels of Conv₁ in φ(X) = Conv₂(ReLU(Conv₁(X))).
        token_learner_kernel_px: kernel size of Conv₁ (odd; Conv₂ is always 1×1).
        num_heads: attention heads of the intent chain and of the predictor's cross attention.
        num_layers: TransformerEncoder layers of the intent chain.
        feedforward_dim: hidden width of each transformer layer's feed-forward block.
        dropout: dropout in the transformer layers and the predictor's cross attention.
        norm_first: pre-norm transformer layers (False: PyTorch's default post-norm).
        token_index_embedding: add a learned embedding per token index (see module docstring).
        history_frames: history frames F (t-1.5, t-1.0, t-0.5, t).
        num_modes: trajectory modes K.
        future_steps: trajectory points per mode (t+0.5 … t+3.0 s).
        predictor_hidden: hidden width of the MLP that decodes a fused mode query into points.
        output_scale_m: metres per unit of the MLP's output (trajectories = scale · MLP(·)).
            Targets reach 10-15 m at 3 s, while an MLP head that starts near 0 moves its outputs
            by roughly lr · fan-in per AdamW step (~1e-2 m at lr 1e-4): unscaled, hundreds of
            steps go into merely reaching the targets' scale. A scale of a few metres puts the
            targets at O(1) units without changing what the network can express. Measured on the
            synthetic dataset (`cpu` profile, future-no-intent, 600 steps): training SmoothL1
            0.28 with 5 m against 1.25 with 1 m. Unused with `target_normalization`.
        target_normalization: trajectories = μ + σ · MLP(·) with μ, σ (future_steps, 2) the
            training targets' per-step mean and spread (buffers set by `TIWM.set_normalization`,
            saved in the state dict).
        feature_position_encoding: add a fixed 2-D sinusoidal encoding to X before the token learner.
        mode_head: one of `MODE_HEADS`: "pooled" (the paper's W_m on the pooled intent) or "query".
        ego_status: the predictor also reads the ego's past poses (not in the paper).
        motion_token: the predictor also reads a raster motion token (`RasterMotionEncoder`, not in
            the paper): a small CNN on the map channels of the frames at t - 0.5 s and t side by
            side and their difference. Raster-only, like the paper's variants.
        ego_motion_head: a training-only head reads the ego's past poses back from the belief
            T_t (`EgoMotionHead`, not in the paper); the planner never sees its output, so the
            model stays raster-only at inference.
    """

    in_channels: int = 6
    input_size_px: int = 256
    input_crop_px: int | None = None
    encoder_widths: tuple[int, ...] = (64, 128, 256, 512)
    encoder_blocks: tuple[int, ...] = (2, 2, 2, 2)
    d_model: int = 256
    num_tokens: int = 16
    token_learner_hidden: int = 64
    token_learner_kernel_px: int = 1
    num_heads: int = 8
    num_layers: int = 2
    feedforward_dim: int = 2048
    dropout: float = 0.1
    norm_first: bool = False
    token_index_embedding: bool = True
    history_frames: int = 4
    num_modes: int = 6
    future_steps: int = 6
    predictor_hidden: int = 128
    output_scale_m: float = 5.0
    target_normalization: bool = False
    feature_position_encoding: bool = False
    mode_head: str = "pooled"
    ego_status: bool = False
    ego_motion_head: bool = False
    motion_token: bool = False

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.type == "int" and (not is_int(value) or value < 1):
                raise ConfigError(f"ModelConfig.{field.name}: must be an integer >= 1, got {value!r}")
            if field.type == "bool" and not isinstance(value, bool):
                raise ConfigError(f"ModelConfig.{field.name}: must be a bool, got {value!r}")
        for name in ("encoder_widths", "encoder_blocks"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or not value or any(
                    not is_int(v) or v < 1 for v in value):
                raise ConfigError(f"ModelConfig.{name}: must be a non-empty tuple of integers >= 1, got {value!r}")
        if len(self.encoder_widths) != len(self.encoder_blocks):
            raise ConfigError(
                f"ModelConfig: encoder_widths {self.encoder_widths} and encoder_blocks {self.encoder_blocks} "
                "need one entry per stage each"
            )
        if self.input_size_px % self.encoder_stride:
            raise ConfigError(
                f"ModelConfig.input_size_px: {self.input_size_px} is not a multiple of the encoder stride "
                f"{self.encoder_stride} ({len(self.encoder_widths)} stages); pick e.g. "
                f"{max(1, round(self.input_size_px / self.encoder_stride)) * self.encoder_stride}"
            )
        crop = self.input_crop_px
        if crop is not None and (not is_int(crop) or crop < self.input_size_px
                                 or crop % self.input_size_px):
            raise ConfigError(f"ModelConfig.input_crop_px: must be None or a multiple of input_size_px "
                              f"{self.input_size_px}, got {crop!r}")
        if self.d_model % self.num_heads:
            raise ConfigError(f"ModelConfig: d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if self.token_learner_kernel_px % 2 == 0:
            raise ConfigError(
                "ModelConfig.token_learner_kernel_px: must be odd (same-size padding), "
                f"got {self.token_learner_kernel_px}"
            )
        dropout = self.dropout
        if not is_number(dropout) or not 0.0 <= dropout < 1.0:
            raise ConfigError(f"ModelConfig.dropout: must be a number in [0, 1), got {self.dropout!r}")
        scale = self.output_scale_m
        if not is_number(scale) or not 0.0 < scale < float("inf"):
            raise ConfigError(f"ModelConfig.output_scale_m: must be a finite number > 0, got {scale!r}")
        if self.mode_head not in MODE_HEADS:
            raise ConfigError(f"ModelConfig.mode_head: unknown {self.mode_head!r}; known: {MODE_HEADS}")
        if self.motion_token and self.in_channels != 6:
            raise ConfigError(f"ModelConfig.motion_token: reads the tiwm6 map channels 2-5, needs in_channels 6, "
                              f"got {self.in_channels}")
        if self.feature_position_encoding and self.d_model % 4:
            raise ConfigError(f"ModelConfig: feature_position_encoding needs d_model divisible by 4, "
                              f"got {self.d_model}")

    @property
    def encoder_stride(self) -> int:
        """Input pixels per feature-map cell: 4 (stem conv + max-pool) · 2 per later stage."""
        return 4 * 2 ** (len(self.encoder_widths) - 1)

    @property
    def feature_map_px(self) -> int:
        """Height = width of the encoder's feature map (8 for 256 px and four stages)."""
        return self.input_size_px // self.encoder_stride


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


class SparseTokenLearner(nn.Module):
    """Paper eq. (1)-(2): T = Σ_hw softmax_hw(φ(X)) ⊙ X with φ(X) = Conv₂(ReLU(Conv₁(X))).

    Shapes: X (B, D, h, w) -> tokens (B, N, D); `attention_maps` gives the weights (B, N, h·w),
    which sum to 1 over h·w for each token.
    """

    def __init__(self, d_model: int, num_tokens: int, hidden: int, kernel_px: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(d_model, hidden, kernel_px, padding=kernel_px // 2)
        self.conv2 = nn.Conv2d(hidden, num_tokens, 1)

    def attention_maps(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) -> softmax weights (B, N, h·w)."""
        logits = self.conv2(F.relu(self.conv1(x)))
        return logits.flatten(2).softmax(dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) -> (B, N, D)."""
        weights = self.attention_maps(x)  # (B, N, hw)
        return torch.bmm(weights, x.flatten(2).transpose(1, 2))  # (B, N, hw) @ (B, hw, D)


def causal_block_mask(num_slots: int, tokens_per_slot: int) -> torch.Tensor:
    """Block-causal attention mask for `nn.TransformerEncoder` (True = may not attend).

    Token of slot i attends to every token of slots j <= i, its own slot included. With the slots
    [T_{t-3}, T_{t-2}, T_{t-1}, T_t, Q], the future queries (the last slot) see all history and
    each other, and no history token sees the queries or a later frame.

    Returns:
        bool (num_slots · tokens_per_slot, num_slots · tokens_per_slot).
    """
    slot = torch.arange(num_slots).repeat_interleave(tokens_per_slot)
    return slot[None, :] > slot[:, None]


class IntentChain(nn.Module):
    """Paper eq. (3): [T_{t-3:t}, I_{t+1}] = TransformerEncoder(Concat(T_{t-3:t}, Q); M).

    Shapes: history tokens (B, F, N, D) -> all slots' outputs (B, F + 1, N, D); slot F - 1 is the
    belief T_t, slot F the intent I_{t+1}.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, n, slots = config.d_model, config.num_tokens, config.history_frames + 1
        self.future_queries = nn.Parameter(torch.randn(n, d) * 0.02)
        self.temporal_embedding = nn.Parameter(torch.randn(slots, d) * 0.02)
        self.token_embedding = nn.Parameter(torch.randn(n, d) * 0.02) if config.token_index_embedding else None
        layer = nn.TransformerEncoderLayer(
            d, config.num_heads, dim_feedforward=config.feedforward_dim, dropout=config.dropout,
            batch_first=True, norm_first=config.norm_first,
        )
        # Nested tensors only help with padding masks; we have none, and they warn under norm_first.
        self.encoder = nn.TransformerEncoder(layer, config.num_layers, enable_nested_tensor=False)
        self.register_buffer("mask", causal_block_mask(slots, n), persistent=False)

    def forward(self, history_tokens: torch.Tensor) -> torch.Tensor:
        """(B, F, N, D) -> (B, F + 1, N, D)."""
        b, frames, n, d = history_tokens.shape
        queries = self.future_queries.expand(b, 1, n, d)
        x = torch.cat([history_tokens, queries], dim=1) + self.temporal_embedding[None, :, None, :]
        if self.token_embedding is not None:
            x = x + self.token_embedding[None, None]
        out = self.encoder(x.reshape(b, (frames + 1) * n, d), mask=self.mask)
        return out.reshape(b, frames + 1, n, d)


class TrajectoryPredictor(nn.Module):
    """Paper §III-D: mode weights, cross attention of K learned mode queries over the context, an
    MLP per fused mode query to future_steps × (x, y).

    Args:
        config: model config (`mode_head`, `target_normalization`, `ego_status`).
        uses_intent: context is [T_t; I_{t+1}] and the "pooled" mode weights pool I_{t+1}
            ("future" variants); otherwise the context is T_t and the weights pool T_t ("current").

    Shapes: belief (B, N, D), intent (B, N, D), ego_status (B, D) or None, motion (B, D) or None ->
    trajectories (B, K, future_steps, 2) in metres, mode_logits (B, K).
    """

    def __init__(self, config: ModelConfig, uses_intent: bool) -> None:
        super().__init__()
        d, k, steps = config.d_model, config.num_modes, config.future_steps
        self.uses_intent = uses_intent
        self.future_steps = steps
        self.mode_head_kind = config.mode_head
        self.output_scale_m = float(config.output_scale_m)
        self.target_normalization = config.target_normalization
        if config.mode_head == "pooled":
            self.mode_head: nn.Module = nn.Linear(d, k)  # W_m
        else:  # one score per mode from its fused query and its own decoded points
            self.mode_head = nn.Sequential(nn.Linear(d + 2 * steps, config.predictor_hidden), nn.ReLU(inplace=True),
                                           nn.Linear(config.predictor_hidden, 1))
        self.mode_queries = nn.Parameter(torch.randn(k, d) * 0.02)
        self.context_type_embedding = nn.Parameter(torch.randn(3, d) * 0.02)  # belief, intent, ego status
        self.cross_attention = nn.MultiheadAttention(d, config.num_heads, dropout=config.dropout, batch_first=True)
        self.norm = nn.LayerNorm(d)
        self.decoder = nn.Sequential(
            nn.Linear(d, config.predictor_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.predictor_hidden, steps * 2),
        )
        if config.target_normalization:
            # Start near μ: small last-layer weights, zero bias (the modes still differ slightly,
            # so winner-take-all can tell them apart from the first step).
            with torch.no_grad():
                self.decoder[-1].weight.mul_(0.1)
                self.decoder[-1].bias.zero_()
            self.register_buffer("target_mean_xy_m", torch.zeros(steps, 2))
            self.register_buffer("target_std_xy_m", torch.ones(steps, 2))

    def forward(self, belief: torch.Tensor, intent: torch.Tensor, ego_status: torch.Tensor | None = None,
                motion: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, D), (B, N, D)[, (B, D)][, (B, D)] -> trajectories (B, K, future_steps, 2), mode_logits (B, K)."""
        b = belief.shape[0]
        parts = [belief + self.context_type_embedding[0]]
        if self.uses_intent:
            parts.append(intent + self.context_type_embedding[1])
        if ego_status is not None:
            parts.append((ego_status + self.context_type_embedding[2])[:, None])
        if motion is not None:  # its own encoder's output layer tells it apart (no type embedding)
            parts.append(motion[:, None])
        context = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]  # (B, N | 2N [+1], D)
        queries = self.mode_queries.expand(b, -1, -1)  # (B, K, D)
        fused, _ = self.cross_attention(queries, context, context, need_weights=False)
        fused = self.norm(queries + fused)
        raw = self.decoder(fused).reshape(b, -1, self.future_steps, 2)  # model units
        if self.target_normalization:
            trajectories = self.target_mean_xy_m + self.target_std_xy_m * raw
        else:
            trajectories = self.output_scale_m * raw
        if self.mode_head_kind == "pooled":
            mode_logits = self.mode_head((intent if self.uses_intent else belief).mean(dim=1))
        else:
            mode_logits = self.mode_head(torch.cat([fused, raw.flatten(2)], dim=-1)).squeeze(-1)
        return trajectories, mode_logits


class _EgoFeatureStatistics(nn.Module):
    """Buffers of the training split's mean and std of `history_features` (set by
    `TIWM.set_normalization`), for modules that read or predict z-scored ego features."""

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
    Measured on the cpu profile it did not help (docs/results.md, scripts/ablate_speed_cues.py).

    Shapes: belief (B, N, D) -> (B, (F-1)·4) predicted z-scored `history_features`.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.mlp = nn.Sequential(nn.Linear(config.num_tokens * config.d_model, config.d_model), nn.ReLU(inplace=True),
                                 nn.Linear(config.d_model, self.num_features))

    def forward(self, belief: torch.Tensor) -> torch.Tensor:
        return self.mlp(belief.flatten(1))


#: tiwm6 channels of the static map (LANE, INTERSECTION, STOP_LINE, CROSSWALK): in ego-centred
#: frames their shift between two frames is the ego's own motion.
MAP_CHANNELS: Final[slice] = slice(2, 6)


class RasterMotionEncoder(nn.Module):
    """One D-wide token from the last two history frames (not in the paper).

    Why: frames are ego-centred, so the ego's speed is in the rasters only as the shift of the map
    between frames; the paper's per-frame encoder must find it by comparing token positions across
    frames, and measured, it does not (its speed probe errs 1.1-1.5 m/s near junctions, where a
    registration of the two frames reads the speed to 0.2 m/s: scripts/speed_readout.py,
    scripts/raster_odometry.py). Here a CNN sees both frames' map channels and their difference at
    pixel level, where a shifted stop line is a band as wide as the ego's travel. Measured on the
    cpu profile it did not help either (docs/results.md, scripts/ablate_speed_cues.py).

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
        return self.out(torch.cat([features.mean(dim=(2, 3)), features.amax(dim=(2, 3))], dim=1))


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
        return self.mlp(self.z_scored(history_poses))


@dataclass
class TIWMOutput:
    """What `TIWM.forward` returns.

    Attributes:
        trajectories: (B, K, future_steps, 2) x_m, y_m at t+0.5 … t+3.0 s in the ego frame at t.
        mode_logits: (B, K) unnormalized mode weights (softmax gives w).
        intent: (B, N, D) I_{t+1}, the transformed future queries.
        belief: (B, N, D) T_t, the transformed tokens of the last history slot.
    """

    trajectories: torch.Tensor
    mode_logits: torch.Tensor
    intent: torch.Tensor
    belief: torch.Tensor

    def best_mode_trajectory(self) -> torch.Tensor:
        """(B, future_steps, 2): the highest-weight mode of each sample (the MAX protocol's plan)."""
        best = self.mode_logits.argmax(dim=1)
        return self.trajectories[torch.arange(len(best), device=best.device), best]


class TIWM(nn.Module):
    """Tokenized Intent World Model.

    Args:
        config: architecture.
        uses_intent_in_decoder: decode from [T_t; I_{t+1}] ("future" variants) or T_t only
            ("current"). The intent chain runs either way (it produces T_t, and the intent loss
            trains I_{t+1}), so every variant has the same parameters. With neither intent input
            nor intent loss, `intent_chain.future_queries` stays in the autograd graph but its
            gradient is exactly zero (the mask hides Q from every token the loss reads), so DDP
            works without `find_unused_parameters`; weight decay still shrinks it.

    Input frames are float (B, F, C, input_size_px, input_size_px), e.g. from `prepare_rasters`.
    """

    def __init__(self, config: ModelConfig, uses_intent_in_decoder: bool = True) -> None:
        super().__init__()
        self.config = config
        self.uses_intent_in_decoder = uses_intent_in_decoder
        self.encoder = ResNetEncoder(config.in_channels, config.encoder_widths, config.encoder_blocks)
        self.projection = nn.Conv2d(self.encoder.out_channels, config.d_model, 1)
        self.token_learner = SparseTokenLearner(
            config.d_model, config.num_tokens, config.token_learner_hidden, config.token_learner_kernel_px)
        self.intent_chain = IntentChain(config)
        self.predictor = TrajectoryPredictor(config, uses_intent_in_decoder)
        self.ego_status = EgoStatusEncoder(config) if config.ego_status else None
        self.ego_motion = EgoMotionHead(config) if config.ego_motion_head else None
        self.motion = RasterMotionEncoder(config) if config.motion_token else None
        if config.feature_position_encoding:
            h = config.feature_map_px
            self.register_buffer("feature_position", position_encoding_2d(config.d_model, h, h), persistent=False)
        else:
            self.feature_position = None

    @torch.no_grad()
    def set_normalization(self, target_mean_xy_m: torch.Tensor, target_std_xy_m: torch.Tensor,
                          ego_feature_mean: torch.Tensor | None = None,
                          ego_feature_std: torch.Tensor | None = None) -> None:
        """Set the training-split statistics: target μ, σ (future_steps, 2) and, with
        `ego_status` or `ego_motion_head`, the mean and std of `history_features`
        ((history_frames - 1) · 4,)."""
        if self.config.target_normalization:
            self.predictor.target_mean_xy_m.copy_(target_mean_xy_m)
            self.predictor.target_std_xy_m.copy_(target_std_xy_m)
        for module in (self.ego_status, self.ego_motion):
            if module is None:
                continue
            if ego_feature_mean is None or ego_feature_std is None:
                raise ValueError("set_normalization: a model with ego_status or ego_motion_head needs the ego "
                                 "feature statistics")
            module.feature_mean.copy_(ego_feature_mean)
            module.feature_std.copy_(ego_feature_std)

    @property
    def target_std_xy_m(self) -> torch.Tensor | None:
        """(future_steps, 2) σ of the targets with `target_normalization`, else None."""
        return self.predictor.target_std_xy_m if self.config.target_normalization else None

    def _check_frames(self, frames: torch.Tensor, num_frames: int | None) -> None:
        c, s = self.config.in_channels, self.config.input_size_px
        expected = (num_frames, c, s, s) if num_frames is not None else (c, s, s)
        got = tuple(frames.shape[1:])
        if got != expected or not frames.is_floating_point():
            raise ValueError(
                f"frames: expected float (B, {', '.join(map(str, expected))}), got {frames.dtype} "
                f"{tuple(frames.shape)}; convert loader rasters with prepare_rasters(rasters, {s})"
            )

    def encode_frame_tokens(self, frames: torch.Tensor) -> torch.Tensor:
        """Encoder + projection + token learner on single frames: (B, C, H, W) -> (B, N, D).

        The training loop calls this on the real frame t+1 for T^gt_{t+1} (intent loss).
        """
        self._check_frames(frames, None)
        return self._tokens(frames)

    def _tokens(self, frames: torch.Tensor) -> torch.Tensor:
        features = self.projection(self.encoder(frames))
        if self.feature_position is not None:
            features = features + self.feature_position
        return self.token_learner(features)

    def forward(self, history_frames: torch.Tensor, history_poses: torch.Tensor | None = None,
                frame_index: torch.Tensor | None = None) -> TIWMOutput:
        """Plan from history frames, oldest first.

        Args:
            history_frames: float (B, F, C, H, W); or, with `frame_index`, the batch's distinct
                frames (U, C, H, W), each encoded once (`tiwm_bench.batching`).
            history_poses: (B, F, 3) ego-frame history poses, read only with `ego_status`.
            frame_index: int64 (B, F) position of each sample's history frame in
                `history_frames` (None: `history_frames` is (B, F, C, H, W)).

        Returns:
            `TIWMOutput`.
        """
        if frame_index is None:
            self._check_frames(history_frames, self.config.history_frames)
            b, frames = history_frames.shape[:2]
            # All frames of all samples go through the encoder as one batch (shared weights).
            tokens = self._tokens(history_frames.flatten(0, 1)).reshape(b, frames, self.config.num_tokens, -1)
        else:
            self._check_frames(history_frames, None)
            b, frames = frame_index.shape
            if frames != self.config.history_frames:
                raise ValueError(f"frame_index: expected (B, {self.config.history_frames}), got "
                                 f"{tuple(frame_index.shape)}")
            tokens = self._tokens(history_frames)[frame_index]  # (U, N, D) -> (B, F, N, D)
        motion = None
        if self.motion is not None:
            if frame_index is None:
                motion = self.motion(history_frames[:, -2], history_frames[:, -1])
            else:
                motion = self.motion(history_frames[frame_index[:, -2]], history_frames[frame_index[:, -1]])
        slots = self.intent_chain(tokens)
        belief, intent = slots[:, frames - 1], slots[:, frames]
        ego = None
        if self.ego_status is not None:
            if history_poses is None:
                raise ValueError("history_poses: a model with ego_status needs the ego's past poses (B, F, 3)")
            ego = self.ego_status(history_poses)
        trajectories, mode_logits = self.predictor(belief, intent, ego, motion)
        return TIWMOutput(trajectories=trajectories, mode_logits=mode_logits, intent=intent, belief=belief)


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level child module, plus the model's own and "total".

    Returns:
        {child name: count, ..., "(own)": parameters registered on the model itself (only if
        any), "total": sum}. Works on meta-device models (counts need no storage).
    """
    counts = {name: sum(p.numel() for p in child.parameters()) for name, child in model.named_children()}
    own = sum(p.numel() for p in model.parameters(recurse=False))
    if own:
        counts["(own)"] = own
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


def format_parameter_counts(counts: dict[str, int], title: str = "parameters") -> str:
    """A small aligned table of `parameter_counts` with millions and shares of the total."""
    total = counts.get("total", sum(counts.values())) or 1
    width = max(len(name) for name in counts)
    lines = [title]
    for name, count in counts.items():
        share = "" if name == "total" else f"  {100.0 * count / total:5.1f} %"
        lines.append(f"  {name:<{width}}  {count:>12,d}  {count / 1e6:8.3f} M{share}")
    return "\n".join(lines)

