"""What the benchmark scripts (scripts/benchmarks/) share: measuring a command's process tree."""
