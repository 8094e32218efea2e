"""`tiwm-bench report RUN_DIR`: the paper's tables, figures and significance checks from scored runs.

One module per step, from reading the runs (`records`) to writing the directory (`write`); the files and
how they aggregate seeds are in docs/report.md.
"""
