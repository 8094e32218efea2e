"""The parts of a training run that `tiwm_bench.train.train_variant` drives: the process group
(`distributed`), the samples and loaders (`data`), the run directory's start and resume (`resume`) and one
epoch of optimisation and validation (`epoch`)."""
