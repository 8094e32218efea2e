"""TIWM training losses (paper eq. (4)-(6), SPEC §7) as pure functions of tensors.

- Trajectory loss: λ_traj · (SmoothL1 of the winner-take-all mode against the target + cross
  entropy of the mode logits towards that mode). The winner is the mode with the smallest ADE
  (mean L2 over the future steps); regressing only the winner lets the K modes specialise instead
  of all collapsing onto the mean future.
- Intent loss: λ_intent · mean over batch and tokens of ‖normalize(I_{t+1}) − normalize(T^gt_{t+1})‖₂,
  normalized along D. The paper's λ_intent is 100; its variants switch the term on or off.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: Paper §IV-C: "L_intent = 100" for the two with-intent-loss variants.
PAPER_INTENT_LOSS_WEIGHT = 100.0


def _check_trajectories(trajectories: torch.Tensor, mode_logits: torch.Tensor, target_xy_m: torch.Tensor) -> None:
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories: expected (B, K, T, 2), got {tuple(trajectories.shape)}")
    b, k, t, _ = trajectories.shape
    if tuple(mode_logits.shape) != (b, k):
        raise ValueError(f"mode_logits: expected ({b}, {k}) to match trajectories, got {tuple(mode_logits.shape)}")
    if tuple(target_xy_m.shape) != (b, t, 2):
        raise ValueError(
            f"target_xy_m: expected ({b}, {t}, 2) to match trajectories (pass target_poses[..., :2]), "
            f"got {tuple(target_xy_m.shape)}"
        )


def best_mode_by_ade(trajectories: torch.Tensor, target_xy_m: torch.Tensor) -> torch.Tensor:
    """Index of the mode with the smallest ADE to the target.

    Args:
        trajectories: (B, K, T, 2) predicted x_m, y_m.
        target_xy_m: (B, T, 2) ground truth.

    Returns:
        int64 (B,); ties go to the lowest index.
    """
    ade_m = torch.linalg.vector_norm(trajectories - target_xy_m[:, None], dim=-1).mean(dim=-1)  # (B, K)
    return ade_m.argmin(dim=1)


@dataclass(frozen=True)
class TrajectoryLoss:
    """Terms of the trajectory loss (all scalars but `best_mode`).

    Attributes:
        total: weight · (regression + classification), the term to back-propagate.
        regression: SmoothL1 of the best mode, mean over B, T and (x, y).
        classification: cross entropy of the mode logits towards the best mode, mean over B.
        best_mode: int64 (B,) winner-take-all mode index.
    """

    total: torch.Tensor
    regression: torch.Tensor
    classification: torch.Tensor
    best_mode: torch.Tensor


def trajectory_loss(trajectories: torch.Tensor, mode_logits: torch.Tensor, target_xy_m: torch.Tensor,
                    weight: float = 1.0, smooth_l1_beta_m: float = 1.0) -> TrajectoryLoss:
    """Winner-take-all SmoothL1 + mode cross entropy, scaled by λ_traj (paper eq. (4)).

    Args:
        trajectories: (B, K, T, 2) predicted x_m, y_m.
        mode_logits: (B, K).
        target_xy_m: (B, T, 2) ground truth x_m, y_m (the loader's `target_poses[..., :2]`).
        weight: λ_traj.
        smooth_l1_beta_m: SmoothL1's switch from quadratic to linear, in metres.

    Raises:
        ValueError: shapes disagree.
    """
    _check_trajectories(trajectories, mode_logits, target_xy_m)
    # The winner is a discrete choice: no gradient flows through the selection itself.
    best = best_mode_by_ade(trajectories.detach(), target_xy_m)
    chosen = trajectories[torch.arange(len(best), device=best.device), best]  # (B, T, 2)
    regression = F.smooth_l1_loss(chosen, target_xy_m, beta=smooth_l1_beta_m)
    classification = F.cross_entropy(mode_logits, best)
    return TrajectoryLoss(weight * (regression + classification), regression, classification, best)


def intent_loss(intent: torch.Tensor, target_tokens: torch.Tensor, weight: float = PAPER_INTENT_LOSS_WEIGHT,
                detach_target: bool = True) -> torch.Tensor:
    """λ_intent · mean_{b,n} ‖normalize(I_{t+1}[b, n]) − normalize(T^gt_{t+1}[b, n])‖₂ (paper eq. (6)).

    Args:
        intent: (B, N, D) I_{t+1}.
        target_tokens: (B, N, D) the token learner's output on the real frame t+1.
        weight: λ_intent.
        detach_target: stop the gradient into the target, so the loss moves the intent towards the
            tokens and not the token learner towards whatever the intent predicts (which would let
            both collapse onto a constant).

    Returns:
        scalar. 0 for identical directions, √2 · weight for orthogonal ones, 2 · weight for
        opposite ones.

    Raises:
        ValueError: shapes differ.
    """
    if intent.ndim != 3 or intent.shape != target_tokens.shape:
        raise ValueError(
            f"intent {tuple(intent.shape)} and target_tokens {tuple(target_tokens.shape)}: expected the same (B, N, D)"
        )
    if detach_target:
        target_tokens = target_tokens.detach()
    difference = F.normalize(intent, dim=-1) - F.normalize(target_tokens, dim=-1)
    # sqrt(x + eps²) - eps instead of a plain norm: the norm's gradient is undefined at 0, which a
    # perfect prediction reaches; the eps shift keeps the value 0 there and the gradient finite.
    eps = 1e-6
    distance = torch.sqrt(difference.square().sum(dim=-1) + eps * eps) - eps  # (B, N)
    return weight * distance.mean()
