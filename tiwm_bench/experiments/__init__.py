"""Experiments that chain training, evaluation and the report: the paper's ablation."""
