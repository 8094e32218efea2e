"""tiwm_bench: the TIWM model, its ablation variants, baselines and open-loop metrics.

Modules: `metrics` (pure numpy L2 / ADE / FDE under the MAX and AVG protocols, best-of-K),
`baselines` (mean trajectory, stationary, constant velocity, constant acceleration, linear fit),
`resnet` (ResNet-18, any input channels), `model` (Sparse Token Learner, intent chain,
multi-modal trajectory predictor), `losses` (winner-take-all trajectory loss, intent loss),
`intent_target` (EMA / online target tokens), `batching` (grouped batches, each frame encoded
once), `diagnostics` (token rank, cosine, speed probe), `variants` (the four Table I variants and
the ego-status row), `profiles` (`paper`, `cpu`, `smoke`), `train`, `checkpoint` (tensors and plain
data only, read weights-only), `run_dir` (run.json, locks, clean-up of a failed start), `evaluation`,
`significance` (scenario bootstrap), `report`, `cli` (`tiwm-bench`).
"""
