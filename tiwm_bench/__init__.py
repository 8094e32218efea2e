"""tiwm_bench: the TIWM model, its ablation variants, baselines and open-loop metrics (SPEC §7–8).

Modules: `metrics` (pure numpy L2 / ADE / FDE under the MAX and AVG protocols, best-of-K),
`baselines` (constant velocity and stationary reference planners), `resnet` (ResNet-18, any input
channels), `model` (Sparse Token Learner, intent chain, multi-modal trajectory predictor),
`losses` (winner-take-all trajectory loss, intent loss), `variants` (the four Table I variants),
`profiles` (`paper`, `cpu`, `smoke`: model and training settings), `cli` (`tiwm-bench`).
"""
