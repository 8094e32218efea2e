"""The multi-modal trajectory predictor: K mode queries cross-attend to the context tokens and
decode K trajectories and their weights."""

from __future__ import annotations

import torch
from torch import nn

from tiwm_bench.model.config import ModelConfig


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

    target_mean_xy_m: torch.Tensor  # buffers, with `target_normalization` only
    target_std_xy_m: torch.Tensor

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
            last = self.decoder[-1]
            assert isinstance(last, nn.Linear)
            with torch.no_grad():
                last.weight.mul_(0.1)
                last.bias.zero_()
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
