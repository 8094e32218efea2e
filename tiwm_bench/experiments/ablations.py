"""`tiwm-bench run all-ablations`: the paper's experiment on the user's data (`run_all_ablations`): it
trains every variant and the MLP baseline for every seed, scores them and the reference baselines on the
validation split, and writes the report."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

from tiwm_bench.core.run_dir import owned_output_dir, seed_run_dir
from tiwm_bench.evaluation.run import EvalOptions, evaluate_reference, evaluate_run
from tiwm_bench.model.profiles import Profile, get_profile
from tiwm_bench.model.variants import VARIANT_NAMES, VariantSpec, get_variant
from tiwm_bench.report.write import write_report
from tiwm_bench.training.mlp_baseline import PLANNER as MLP_BASELINE
from tiwm_bench.training.mlp_baseline import MLPBaselineConfig, train_mlp_baseline
from tiwm_bench.training.train import TrainOptions, train_variant
from tiwm_data.core.checks import require_int
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.raster.config import HistoryFrame

#: Reference planners scored beside the variants, floor first (mean-trajectory is fitted on the
#: training split, the others need no training).
REFERENCE_BASELINES: Final[tuple[str, ...]] = (
    "mean-trajectory", "stationary", "constant-velocity", "constant-acceleration", "linear-fit")


def run_directory(out_dir: Path, planner: str, seed: int, num_seeds: int) -> Path:
    """Where `planner`'s run with `seed` lives: OUT/<planner> for one seed, OUT/<planner>/seed-<s> else."""
    return seed_run_dir(out_dir / "baselines" / planner if planner == MLP_BASELINE else out_dir / planner, seed,
                        num_seeds)


def _say(message: str) -> None:
    print(f"[all-ablations] {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class AblationOptions:
    """How `run_all_ablations` runs. Frozen; validated on construction.

    Attributes:
        seeds: how many seeds per planner: seed, seed + 1, …
        seed: the first seed (None: the profile's).
        epochs: override the profile's epochs.
        variants: which TIWM variants (default all, Table I order).
        resume, overwrite, progress, num_workers, device, performance, history_frame: passed to every
            training run (`TrainOptions`); `device` and `num_workers` also score the runs.
        log: where the progress lines go (default stderr).
    """

    seeds: int = 1
    seed: int | None = None
    epochs: int | None = None
    variants: tuple[str, ...] = VARIANT_NAMES
    resume: bool = False
    overwrite: bool = False
    progress: bool = True
    num_workers: int = 0
    device: str | None = None
    performance: Mapping[str, Any] | None = None
    history_frame: HistoryFrame | None = None
    log: Callable[[str], None] = _say

    def __post_init__(self) -> None:
        require_int("seeds", self.seeds, 1)

    def train_options(self, seed: int) -> TrainOptions:
        """The options of one training run with `seed`."""
        return TrainOptions(epochs=self.epochs, seed=seed, resume=self.resume, overwrite=self.overwrite,
                            device=self.device, progress=self.progress, num_workers=self.num_workers,
                            performance=self.performance, history_frame=self.history_frame)


@dataclass(frozen=True)
class AblationRun:
    """One run of the experiment: the planner, its training seed (None: training-free) and its directory."""

    planner: str
    seed: int | None
    run_dir: Path


@dataclass(frozen=True)
class AblationResult:
    """What `run_all_ablations` returns: the report directory, the seconds it took and every run."""

    report_dir: Path
    wall_s: float
    runs: tuple[AblationRun, ...]


def run_all_ablations(data: str | Path, profile: str | Profile, out_dir: str | Path,
                      options: AblationOptions = AblationOptions()) -> AblationResult:
    """Train, score and report every variant and baseline.

    The directory:

        OUT/<variant>/                      one run per variant (one seed), or
        OUT/<variant>/seed-<s>/             one per seed with seeds > 1
        OUT/baselines/mlp-ego-history[/seed-<s>]/
        OUT/baselines/<name>/eval.json      each of REFERENCE_BASELINES
        OUT/report/                         Table I/II (md, csv, json), Fig. 2/3 (png), report.md

    Every run directory gets its eval.json (`tiwm_bench.evaluation.run`). Interrupted? Run the same
    command with `resume`: finished runs are kept, the interrupted one continues from its last
    checkpoint. The whole experiment holds OUT's lock (`tiwm_bench.core.run_dir.owned_output_dir`),
    and each run its own directory's, so a second all-ablations into OUT, or a run or eval into one
    of its directories, is refused with one line while this one works. The dataset is opened before
    anything is written; if nothing was trained, OUT is removed again when this call created it.

    Args:
        data: dataset directory.
        profile: a `Profile` or registry name (paper, cpu, smoke).
        out_dir: the ablation's directory.
        options: seeds, variants and the training runs' options (`AblationOptions`).

    Raises:
        ConfigError: unknown profile or variant (before anything is trained).
        DatasetError: the dataset cannot be opened (before anything is written).
        OutputDirError: another process holds OUT or one of its run directories; from the runs.
        TrainingError: from the runs.
    """
    prof = get_profile(profile) if isinstance(profile, str) else profile
    specs = [get_variant(name) for name in options.variants]  # unknown names fail before any training
    first_seed = prof.train.seed if options.seed is None else options.seed
    seed_list = [first_seed + i for i in range(options.seeds)]
    out = Path(out_dir)
    open_dataset(data)  # a missing or foreign dataset fails here, before OUT exists
    with owned_output_dir(out):
        return _run_all(data, prof, out, specs, seed_list, options)


def _run_all(data: str | Path, prof: Profile, out: Path, specs: list[VariantSpec], seed_list: list[int],
             options: AblationOptions) -> AblationResult:
    log, seeds = options.log, options.seeds
    scoring = EvalOptions(num_workers=options.num_workers, device=options.device)
    started = time.perf_counter()
    runs: list[AblationRun] = []
    for s in seed_list:
        for spec in specs:
            run_dir = run_directory(out, spec.name, s, seeds)
            log(f"train {spec.name} (profile {prof.name}, seed {s}) -> {run_dir}")
            train_variant(data, spec, prof, run_dir, options.train_options(s))
            document = evaluate_run(run_dir, data, scoring)
            log(f"{spec.name} seed {s}: val ADE {document['metrics']['ade_m']['mean']:.3f} m")
            runs.append(AblationRun(spec.name, s, run_dir))
        mlp_dir = run_directory(out, MLP_BASELINE, s, seeds)
        log(f"train {MLP_BASELINE} (seed {s}) -> {mlp_dir}")
        train_mlp_baseline(data, mlp_dir, replace(MLPBaselineConfig(), seed=s), resume=options.resume,
                           overwrite=options.overwrite)
        document = evaluate_run(mlp_dir, data)
        log(f"{MLP_BASELINE} seed {s}: val ADE {document['metrics']['ade_m']['mean']:.3f} m")
        runs.append(AblationRun(MLP_BASELINE, s, mlp_dir))
    for name in REFERENCE_BASELINES:
        document = evaluate_reference(name, data, out_dir=out / "baselines" / name)
        log(f"{name}: val ADE {document['metrics']['ade_m']['mean']:.3f} m")
        runs.append(AblationRun(name, None, out / "baselines" / name))
    report_dir = write_report(out)
    wall_s = time.perf_counter() - started
    log(f"report -> {report_dir} ({wall_s:.0f} s in all)")
    return AblationResult(report_dir=report_dir, wall_s=wall_s, runs=tuple(runs))
