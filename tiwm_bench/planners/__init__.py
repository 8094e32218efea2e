"""Planners that need no training: the reference baselines every table is compared with."""
