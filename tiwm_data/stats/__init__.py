"""Realism statistics for `tiwm-data info`: pure per-scenario figures folded into mergeable histograms.

Each figure is a small function in its own module; `accumulator.compute_statistics` streams them over a
dataset in bounded memory and `formatting.format_statistics` renders the result (docs/synthetic.md, Realism).
"""
