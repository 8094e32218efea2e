"""From feature maps to belief and intent: the sparse token learner and the intent chain (a
transformer over history tokens and future queries under a causal block mask)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tiwm_bench.model.config import ModelConfig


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
        logits: torch.Tensor = self.conv2(F.relu(self.conv1(x)))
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
        # is_causal=False says what PyTorch would otherwise find out by comparing the block mask with
        # a square causal one on every call (a host-device sync, and a torch.compile graph break)
        out: torch.Tensor = self.encoder(x.reshape(b, (frames + 1) * n, d), mask=self.mask, is_causal=False)
        return out.reshape(b, frames + 1, n, d)
