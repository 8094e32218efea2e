"""The TIWM network that wires the parts together, its output, and parameter counts."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.ego_cues import EgoMotionHead, EgoStatusEncoder, RasterMotionEncoder
from tiwm_bench.model.inputs import position_encoding_2d
from tiwm_bench.model.predictor import TrajectoryPredictor
from tiwm_bench.model.resnet import ResNetEncoder
from tiwm_bench.model.tokens import IntentChain, SparseTokenLearner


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
        tokens: torch.Tensor = self.token_learner(features)
        return tokens

    def forward(self, history_frames: torch.Tensor, history_poses: torch.Tensor | None = None,
                frame_index: torch.Tensor | None = None) -> TIWMOutput:
        """Plan from history frames, oldest first.

        Args:
            history_frames: float (B, F, C, H, W); or, with `frame_index`, the batch's distinct
                frames (U, C, H, W), each encoded once (`tiwm_bench.training.batching`).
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
