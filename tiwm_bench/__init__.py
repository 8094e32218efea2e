"""tiwm_bench: planners, baselines and open-loop metrics for TIWM-style benchmarks (SPEC §7–8).

Modules: `metrics` (pure numpy L2 / ADE / FDE under the MAX and AVG protocols, best-of-K),
`baselines` (constant velocity and stationary reference planners), `cli` (`tiwm-bench`).
"""
