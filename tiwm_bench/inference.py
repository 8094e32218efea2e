"""Batched TIWM inference over a raster loader: what validation during training and `tiwm-bench
eval` both run, so the two score the same predictions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader

from tiwm_bench.model import TIWM, prepare_rasters

__all__ = ["LoaderPredictions", "predict_loader"]


@dataclass(frozen=True)
class LoaderPredictions:
    """Predictions for every sample of a loader, in loader order.

    Attributes:
        index: int64 (S,) the dataset index of each sample (the loader's "index" field).
        modes_xy_m: float64 (S, K, T, 2) every mode's rear-axle x_m, y_m in the ego frame at t.
        mode_weights: float64 (S, K) softmax of the mode logits.
        target_xy_m: float64 (S, T, 2) the logged future (the loader's target poses).
        history_poses: float64 (S, F, 3) the ego's past poses (the loader's history poses).
        belief_tokens: float32 (S, N·D) T_t flattened, with `with_tokens` (else None).
    """

    index: np.ndarray
    modes_xy_m: np.ndarray
    mode_weights: np.ndarray
    target_xy_m: np.ndarray
    history_poses: np.ndarray
    belief_tokens: np.ndarray | None = None

    def best_mode_xy_m(self) -> np.ndarray:
        """(S, T, 2): the highest-weight mode of each sample (the MAX protocol's plan)."""
        return self.modes_xy_m[np.arange(len(self.index)), self.mode_weights.argmax(axis=1)]


@torch.no_grad()
def predict_loader(model: TIWM, loader: DataLoader, input_size_px: int, device: torch.device,
                   with_tokens: bool = False) -> LoaderPredictions:
    """Run `model` in eval mode over `loader` (frames t-1.5 … t only; t+0.5 s is not read)."""
    was_training = model.training
    model.eval()
    index, modes, weights, targets, history, tokens = [], [], [], [], [], []
    try:
        for batch in loader:
            frames = prepare_rasters(batch["rasters"].to(device, non_blocking=True), input_size_px,
                                     model.config.input_crop_px)
            out = model(frames[:, :-1], batch["history_poses"].to(device, non_blocking=True))
            index.append(batch["index"].numpy())
            modes.append(out.trajectories.double().cpu().numpy())
            weights.append(torch.softmax(out.mode_logits.double(), dim=1).cpu().numpy())
            targets.append(batch["target_poses"][..., :2].double().numpy())
            history.append(batch["history_poses"].double().numpy())
            if with_tokens:
                tokens.append(out.belief.flatten(1).float().cpu().numpy())
    finally:
        model.train(was_training)
    return LoaderPredictions(np.concatenate(index), np.concatenate(modes), np.concatenate(weights),
                             np.concatenate(targets), np.concatenate(history),
                             np.concatenate(tokens) if with_tokens else None)
