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

from tiwm_bench.model.config import MODE_HEADS, ModelConfig
from tiwm_bench.model.ego_cues import MAP_CHANNELS, EgoMotionHead, EgoStatusEncoder, RasterMotionEncoder
from tiwm_bench.model.inputs import history_features, position_encoding_2d, prepare_rasters
from tiwm_bench.model.predictor import TrajectoryPredictor
from tiwm_bench.model.tiwm import TIWM, TIWMOutput, format_parameter_counts, parameter_counts
from tiwm_bench.model.tokens import IntentChain, SparseTokenLearner, causal_block_mask

__all__ = [
    "EgoMotionHead",
    "EgoStatusEncoder",
    "IntentChain",
    "MAP_CHANNELS",
    "MODE_HEADS",
    "ModelConfig",
    "RasterMotionEncoder",
    "SparseTokenLearner",
    "TIWM",
    "TIWMOutput",
    "TrajectoryPredictor",
    "causal_block_mask",
    "format_parameter_counts",
    "history_features",
    "parameter_counts",
    "position_encoding_2d",
    "prepare_rasters",
]
