"""Scoring planners and runs: per-sample scores of any planner, and eval.json for a run."""
