"""Target tokens T^gt_{t+1} for the intent loss (paper eq. (6)): the tokenizer on the real frame t+1,
an exponential moving average of the online model ("ema") or the online model itself ("online")."""

from __future__ import annotations

import copy
from typing import Any

import torch

from tiwm_bench.model.profiles import INTENT_TARGETS, IntentTargetKind
from tiwm_bench.model.tiwm import TIWM


class IntentTarget:
    """Where the intent loss's targets come from.

        target = IntentTarget(model, "ema", decay=0.99)
        tokens = target.tokens(next_frames)      # (B, N, D), no gradient
        ...; optimizer.step(); target.update(model)

    "ema" keeps an exponential moving average of the online model (BYOL, I-JEPA): the target moves
    slowly, so the intent chases a stable representation instead of one that the same step
    reshapes. "online" uses the online model itself. Either way the target runs in eval mode under
    no_grad, so it neither receives gradient nor updates the online model's BatchNorm running
    statistics.

    Args:
        model: the online model (not wrapped in DDP).
        kind: one of `INTENT_TARGETS`.
        decay: τ of the EMA, θ_target ← τ·θ_target + (1 − τ)·θ_online after each `update`.
    """

    def __init__(self, model: TIWM, kind: IntentTargetKind, decay: float) -> None:
        if kind not in INTENT_TARGETS:
            raise ValueError(f"kind: unknown intent target {kind!r}")
        self.kind = kind
        self.decay = float(decay)
        self._online = model
        self._ema: TIWM | None = None
        if kind == "ema":
            self._ema = copy.deepcopy(model).eval()
            self._ema.requires_grad_(False)

    @torch.no_grad()
    def tokens(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) float frames t+1 -> (B, N, D) target tokens, no gradient."""
        if self._ema is not None:
            return self._ema.encode_frame_tokens(frames)
        was_training = self._online.training
        self._online.eval()
        try:
            return self._online.encode_frame_tokens(frames)
        finally:
            self._online.train(was_training)

    @torch.no_grad()
    def update(self, model: TIWM) -> None:
        """After an optimizer step: move the EMA towards `model` (parameters averaged, buffers
        such as BatchNorm statistics copied). No-op for "online"."""
        if self._ema is None:
            return
        for target, online in zip(self._ema.parameters(), model.parameters(), strict=True):
            target.lerp_(online, 1.0 - self.decay)
        for buffer, online_buffer in zip(self._ema.buffers(), model.buffers(), strict=True):
            buffer.copy_(online_buffer)

    def state_dict(self) -> dict[str, Any] | None:
        """The EMA weights for a checkpoint, a plain dict of tensors (None for "online")."""
        return None if self._ema is None else dict(self._ema.state_dict())

    def load_state_dict(self, state: dict[str, Any] | None) -> None:
        if self._ema is not None:
            if state is None:
                raise ValueError("intent target: the checkpoint has no EMA weights")
            self._ema.load_state_dict(state)
