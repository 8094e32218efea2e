"""tiwm_bench: the TIWM model, its ablation variants, baselines, training, open-loop metrics and reports.

Every name lives in one module; the layers and what each folder holds are in docs/architecture.md.
"""
