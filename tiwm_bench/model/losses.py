"""TIWM training losses (paper eq. (4)-(6)) as pure functions of tensors: the winner-take-all trajectory
loss, the intent loss and the auxiliary ego-motion term."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, get_args

import torch
import torch.nn.functional as F

from tiwm_data.core.checks import require_number

#: Paper §IV-C: "L_intent = 100" for the two with-intent-loss variants.
PAPER_INTENT_LOSS_WEIGHT: Final[float] = 100.0

#: How eq. (6) is reduced to a scalar, for unit vectors u = normalize(I), v = normalize(T^gt)
#: with cosine c = u·v per token:
#:   "element_mse"   mean over (B, N, D) of (u − v)²       = mean_{b,n} (2 − 2c) / D
#:                   (`F.mse_loss` of the normalized tensors, the usual PyTorch "L2 loss")
#:   "token_l2_mean" mean over (B, N) of ‖u − v‖₂           = mean_{b,n} √(2 − 2c)
#: With λ = 100, "element_mse" is at most 400 / D (0.78 for orthogonal tokens at D = 256):
#: an auxiliary term beside a trajectory loss of a few units, as the paper's "auxiliary
#: reconstruction loss" reads. "token_l2_mean" is √2 · 100 ≈ 141 for orthogonal tokens and
#: dominates the trajectory loss by ~50× (measured: its gradient on the encoder is 38–88× the
#: trajectory's), so λ = 100 can only have meant a per-element reduction; it stays selectable.
IntentReduction: TypeAlias = Literal["element_mse", "token_l2_mean"]
INTENT_REDUCTIONS: Final[tuple[IntentReduction, ...]] = get_args(IntentReduction)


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
    ade_m: torch.Tensor = torch.linalg.vector_norm(trajectories - target_xy_m[:, None], dim=-1).mean(dim=-1)  # (B, K)
    return ade_m.argmin(dim=1)


@dataclass(frozen=True)
class TrajectoryLossConfig:
    """The trajectory loss's settings (paper eq. (4) and the choices beyond it). Frozen; validated on construction.

    Attributes:
        weight: λ_traj.
        smooth_l1_beta_m: SmoothL1's switch from quadratic to linear, in metres (in units of the
            targets' spread when `trajectory_loss` is given `target_std_xy_m`).
        mode_label_temperature_m: None trains the mode logits towards the winner-take-all mode (a
            hard label); τ > 0 towards softmax(−ADE_k / τ) instead.
        top1_weight: weight of an extra SmoothL1 on the highest-weight mode (0: none).
    """

    weight: float = 1.0
    smooth_l1_beta_m: float = 1.0
    mode_label_temperature_m: float | None = None
    top1_weight: float = 0.0

    def __post_init__(self) -> None:
        require_number("TrajectoryLossConfig.weight", self.weight, inclusive=False)
        require_number("TrajectoryLossConfig.smooth_l1_beta_m", self.smooth_l1_beta_m, inclusive=False)
        if self.mode_label_temperature_m is not None:
            require_number("TrajectoryLossConfig.mode_label_temperature_m", self.mode_label_temperature_m,
                           inclusive=False)
        require_number("TrajectoryLossConfig.top1_weight", self.top1_weight)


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
                    config: TrajectoryLossConfig = TrajectoryLossConfig(),
                    target_std_xy_m: torch.Tensor | None = None) -> TrajectoryLoss:
    """Winner-take-all SmoothL1 + mode cross entropy, scaled by λ_traj (paper eq. (4)).

    The winner is the mode with the smallest ADE (mean L2 over the future steps); regressing only
    the winner lets the K modes specialise instead of all collapsing onto the mean future.

    Args:
        trajectories: (B, K, T, 2) predicted x_m, y_m.
        mode_logits: (B, K).
        target_xy_m: (B, T, 2) ground truth x_m, y_m (the loader's `target_poses[..., :2]`).
        config: λ_traj, SmoothL1's β, the mode labels and the top-1 term.
        target_std_xy_m: (T, 2) per-step, per-axis spread of the training targets. When given,
            the SmoothL1 compares (prediction − μ)/σ with (target − μ)/σ, i.e. the error divided
            by σ (μ cancels), so the 0.5 s and the 3 s waypoints weigh alike. The winner is
            still chosen by ADE in metres.

    Raises:
        ValueError: shapes disagree.
    """
    _check_trajectories(trajectories, mode_logits, target_xy_m)
    if target_std_xy_m is not None and tuple(target_std_xy_m.shape) != tuple(target_xy_m.shape[1:]):
        raise ValueError(f"target_std_xy_m: expected {tuple(target_xy_m.shape[1:])}, "
                         f"got {tuple(target_std_xy_m.shape)}")

    beta = config.smooth_l1_beta_m

    def smooth_l1(plan_xy_m: torch.Tensor) -> torch.Tensor:
        if target_std_xy_m is None:
            return F.smooth_l1_loss(plan_xy_m, target_xy_m, beta=beta)
        return F.smooth_l1_loss(plan_xy_m / target_std_xy_m, target_xy_m / target_std_xy_m, beta=beta)

    rows = torch.arange(len(trajectories), device=trajectories.device)
    # The winner is a discrete choice: no gradient flows through the selection itself.
    best = best_mode_by_ade(trajectories.detach(), target_xy_m)
    regression = smooth_l1(trajectories[rows, best])
    temperature_m = config.mode_label_temperature_m
    if temperature_m is None:
        classification = F.cross_entropy(mode_logits, best)
    else:
        ade_m = torch.linalg.vector_norm(trajectories.detach() - target_xy_m[:, None], dim=-1).mean(dim=-1)
        classification = F.cross_entropy(mode_logits, torch.softmax(-ade_m / temperature_m, dim=1))
    if config.top1_weight > 0:
        regression = regression + config.top1_weight * smooth_l1(trajectories[rows, mode_logits.detach().argmax(dim=1)])
    return TrajectoryLoss(config.weight * (regression + classification), regression, classification, best)


def intent_loss(intent: torch.Tensor, target_tokens: torch.Tensor, weight: float = PAPER_INTENT_LOSS_WEIGHT,
                reduction: IntentReduction = "element_mse") -> torch.Tensor:
    """λ_intent · reduce(normalize(I_{t+1}) − normalize(T^gt_{t+1})) (paper eq. (6)), normalized along D.

    The paper's λ_intent is 100; its variants switch the term on or off. Eq. (6) writes a plain
    ‖·‖₂ and does not say how it is reduced over batch, tokens and D; `INTENT_REDUCTIONS` names the
    two readings.

    Args:
        intent: (B, N, D) I_{t+1}.
        target_tokens: (B, N, D) tokens of the real frame t+1. Always detached here: the loss
            moves the intent towards the target and never the target towards the intent (which
            would let both collapse onto a constant); where the target comes from (an EMA
            encoder or the online one) is the training loop's choice.
        weight: λ_intent.
        reduction: one of `INTENT_REDUCTIONS` (see there for both closed forms).

    Returns:
        scalar. For identical directions 0; for orthogonal ones 2·weight/D ("element_mse") or
        √2·weight ("token_l2_mean"); for opposite ones 4·weight/D or 2·weight.

    Raises:
        ValueError: shapes differ or an unknown reduction.
    """
    if intent.ndim != 3 or intent.shape != target_tokens.shape:
        raise ValueError(
            f"intent {tuple(intent.shape)} and target_tokens {tuple(target_tokens.shape)}: expected the same (B, N, D)"
        )
    difference = F.normalize(intent, dim=-1) - F.normalize(target_tokens.detach(), dim=-1)
    if reduction == "element_mse":
        return weight * difference.square().mean()
    if reduction == "token_l2_mean":
        # sqrt(x + eps²) - eps instead of a plain norm: the norm's gradient is undefined at 0,
        # which a perfect prediction reaches; the shift keeps the value 0 there and the gradient finite.
        eps = 1e-6
        distance = torch.sqrt(difference.square().sum(dim=-1) + eps * eps) - eps  # (B, N)
        return weight * distance.mean()
    raise ValueError(f"reduction: unknown {reduction!r}; known: {INTENT_REDUCTIONS}")


def ego_motion_loss(predicted: torch.Tensor, target: torch.Tensor, weight: float = 1.0) -> torch.Tensor:
    """weight · mean over (B, features) of (predicted − target)², the auxiliary ego-motion term
    (not in the paper; `tiwm_bench.model.ego_cues.EgoMotionHead`).

    Args:
        predicted: (B, E) the head's z-scored `history_features`.
        target: (B, E) the logged ones, z-scored with the same statistics (no gradient flows to it).
        weight: the term's weight (`TrainConfig.ego_motion_loss_weight`).

    Raises:
        ValueError: shapes differ.
    """
    if predicted.ndim != 2 or predicted.shape != target.shape:
        raise ValueError(f"predicted {tuple(predicted.shape)} and target {tuple(target.shape)}: "
                         "expected the same (B, E)")
    return weight * (predicted - target.detach()).square().mean()
