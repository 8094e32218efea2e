"""`tiwm-bench eval`: score a finished run (`evaluate_run`) or a reference planner (`evaluate_reference`)
with every metric of `tiwm_bench.metrics` and write the result, stamped with what produced it, as
eval.json (`EVAL_FORMAT`) beside its per-sample file."""

from __future__ import annotations

import json
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias, get_args

import numpy as np
import torch
from torch.utils.data import DataLoader

from tiwm_bench.core.checkpoint import CHECKPOINT_DIR, LAST_CHECKPOINT, checkpoint_name, load_checkpoint
from tiwm_bench.core.labels import BASELINE_LABELS, COLLISION_LABELS, METRIC_LABELS
from tiwm_bench.core.run_dir import RUN_FILE, OwnedWrites, owned_output_dir
from tiwm_bench.evaluation.scoring import (
    Planner,
    SampleScores,
    baseline_planner,
    evaluate_planner,
    lookup_planner,
    samples_path,
    single_plan,
    split_scenarios,
    write_samples,
)
from tiwm_bench.metrics.open_loop import PROTOCOL_HORIZONS_S, MetricInputError
from tiwm_bench.model.config import ModelConfig
from tiwm_bench.model.inference import DeviceSettings, predict_loader, torch_device
from tiwm_bench.model.profiles import PRECISIONS, Precision
from tiwm_bench.model.tiwm import TIWM
from tiwm_bench.model.variants import VariantSpec, build_model
from tiwm_bench.planners.baselines import FITTED_BASELINES, Baseline, FittedBaseline, get_baseline
from tiwm_bench.training.mlp_baseline import RUN_FORMAT as MLP_RUN_FORMAT
from tiwm_bench.training.mlp_baseline import load_mlp, load_sample_poses, plan_mlp
from tiwm_bench.training.train import RUN_FORMAT as TIWM_RUN_FORMAT
from tiwm_data.core.checks import require_int
from tiwm_data.core.errors import OutputDirError, one_line
from tiwm_data.dataset.reader import Dataset, open_dataset
from tiwm_data.dataset.samples import SampleSpec, history_poses_in_ego_frame_batch
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.raster.config import HISTORY_FRAMES, RasterConfig
from tiwm_data.raster.loader import RasterSampleDataset, RasterSource, SampleSplit
from tiwm_data.storage.writer import atomic_write_json

#: eval.json, one JSON object:
#:
#:     format                  EVAL_FORMAT
#:     kind, planner           `PlannerKind`; the variant or baseline name
#:     table_label             the row label for Table I
#:     checkpoint_epoch, profile, num_parameters; raster_source and precision (TIWM runs; precision
#:                             only when not fp32)
#:     dataset                 {path, content_hash} of the data it was scored on; split, num_samples
#:     protocol                {step_s, future_steps, horizons_s}
#:     metrics                 `SampleScores.summary()`: MAX/AVG L2, ADE/FDE, minADE_K/minFDE_K,
#:                             mode_accuracy, speed_split (stopped / moving ADE, FDE and counts), collision
#:     run_dir, seed
#:     trained_on              content hash of the training dataset (runs and fitted baselines)
#:     config                  the run's model and train configs (runs), or the baseline's parameters
#:                             (a fitted baseline's under its `parameters_name`, e.g. mean_xy_m)
#:     samples                 {file, format, num_rows, num_bytes, sha256} of the per-sample scores written
#:                             beside it (`samples_path`: eval-samples.parquet); only in a written eval.json
EVAL_FORMAT: Final[str] = "tiwm-eval-1"
EVAL_FILE: Final[str] = "eval.json"

#: What produced a scored planner (eval.json "kind"): a TIWM run, an MLP-baseline run or a reference planner.
PlannerKind: TypeAlias = Literal["tiwm", "mlp-baseline", "baseline"]
PLANNER_KINDS: Final[tuple[PlannerKind, ...]] = get_args(PlannerKind)


@dataclass(frozen=True)
class EvalOptions:
    """How `evaluate_run` scores a run. Frozen; validated on construction.

    Attributes:
        split: the samples to score.
        checkpoint: epoch whose checkpoint to score (None: the last one).
        device: torch device (None: cuda when available).
        batch_size, num_workers: the raster loader's batch size and worker processes (TIWM runs).
        write: write eval.json into the run directory (checkpoint None only: an older epoch's
            score goes to eval-epoch-NNN.json).
        spec: the sampling of the scored samples.
    """

    split: SampleSplit = "val"
    checkpoint: int | None = None
    device: str | torch.device | None = None
    batch_size: int = 64
    num_workers: int = 0
    write: bool = True
    spec: SampleSpec = SampleSpec()

    def __post_init__(self) -> None:
        require_int("EvalOptions.checkpoint", self.checkpoint, 1, none_ok=True)
        require_int("EvalOptions.batch_size", self.batch_size, 1)
        require_int("EvalOptions.num_workers", self.num_workers, 0)


@dataclass(frozen=True)
class PlannerStamp:
    """The part of eval.json that says what was scored (`to_dict`; the optional fields only when set).

    Attributes:
        kind: what produced the planner.
        planner: variant or baseline name.
        table_label: its Table I row label.
        checkpoint_epoch: the scored checkpoint's epoch (MLP runs: their epochs; None for reference planners).
        profile: the training profile (None but for TIWM runs).
        num_parameters: trainable (or fitted) parameters.
        raster_source: where the rasters came from ("cache" or "onthefly"; TIWM runs only).
        precision: the run's precision when it is not fp32 (TIWM runs only).
    """

    kind: PlannerKind
    planner: str
    table_label: str
    checkpoint_epoch: int | None
    profile: str | None
    num_parameters: int
    raster_source: RasterSource | None = None
    precision: Precision | None = None

    def to_dict(self) -> dict[str, Any]:
        stamp = asdict(self)
        for optional in ("raster_source", "precision"):
            if stamp[optional] is None:
                del stamp[optional]
        return stamp


def read_run_json(run_dir: str | Path) -> dict[str, Any]:
    """The run.json of a training run directory (TIWM or MLP baseline).

    Raises:
        OutputDirError: no run.json, or unreadable.
    """
    path = Path(run_dir) / RUN_FILE
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise OutputDirError(f"{run_dir}: not a run directory (no run.json)") from None
    except (OSError, ValueError) as exc:
        raise OutputDirError(f"{path}: unreadable ({exc})") from None
    if not isinstance(document, dict) or "format" not in document:
        raise OutputDirError(f"{path}: not a tiwm run file (no format field)")
    return document


def _protocol(spec: SampleSpec) -> dict[str, Any]:
    return {"step_s": float(spec.step_s), "future_steps": spec.future_steps, "horizons_s": list(PROTOCOL_HORIZONS_S)}


def load_tiwm_model(run_dir: str | Path, checkpoint: int | None = None, device: torch.device | str = "cpu",
                    identity: dict[str, Any] | None = None) -> tuple[TIWM, dict[str, Any]]:
    """The TIWM model of a training run with the weights of `checkpoint` (None: last.pt), on `device`,
    and the checkpoint it was loaded from. `identity`: the run's run.json when the caller has read (and
    checked) it already; None reads it.

    Raises:
        OutputDirError: run.json is not a tiwm training run, or the checkpoint does not fit its model.
    """
    run_dir = Path(run_dir)
    identity = read_run_json(run_dir) if identity is None else identity
    path = run_dir / (LAST_CHECKPOINT if checkpoint is None else f"{CHECKPOINT_DIR}/{checkpoint_name(checkpoint)}")
    try:
        # run.json keeps tuples as JSON lists; ModelConfig validates every field itself.
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                  for k, v in identity["model_config"].items()}
        config = ModelConfig(**fields)
        variant = VariantSpec(**identity["variant"])
        model = build_model(config, variant)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:  # ConfigError is a ValueError
        raise OutputDirError(f"{run_dir / RUN_FILE}: not a usable tiwm run file ({one_line(exc)})") from None
    state = load_checkpoint(path, map_location=device)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise OutputDirError(f"{path}: does not fit the run's model ({one_line(exc)})") from None
    return model.to(device), state


def _tiwm_planner(run_dir: Path, identity: dict[str, Any], data: Path, options: EvalOptions,
                  device: torch.device) -> tuple[Planner, PlannerStamp]:
    model, state = load_tiwm_model(run_dir, options.checkpoint, device, identity)
    config = model.config
    history_frame = identity["train_config"].get("history_frame", "own")
    if history_frame not in HISTORY_FRAMES:
        raise OutputDirError(f"{run_dir / RUN_FILE}: field train_config.history_frame: unknown {history_frame!r}; "
                             f"known: {HISTORY_FRAMES}")
    dataset = RasterSampleDataset(data, split=options.split, config=RasterConfig(history_frame=history_frame))
    loader = DataLoader(dataset, batch_size=options.batch_size, shuffle=False, num_workers=options.num_workers)
    # The run's own precision (bf16 runs validated under autocast while training), on any device.
    settings = DeviceSettings(device, precision=identity.get("precision", "fp32"))
    predictions = predict_loader(model, loader, config.input_size_px, device, settings=settings)
    planner = lookup_planner([dataset.scenario_ids[i] for i in predictions.index],
                             dataset.anchor_frames[predictions.index], predictions.modes_xy_m,
                             predictions.mode_weights)
    stamp = PlannerStamp(
        kind="tiwm", planner=identity["variant"]["name"], table_label=identity["variant"]["table_label"],
        checkpoint_epoch=int(state["epoch"]), profile=identity["profile"],
        num_parameters=sum(p.numel() for p in model.parameters() if p.requires_grad),
        raster_source=dataset.source,
        precision=None if settings.precision == "fp32" else settings.precision,  # as in run.json: fp32 by absence
    )
    return planner, stamp


def _mlp_planner(run_dir: Path, identity: dict[str, Any]) -> tuple[Planner, PlannerStamp]:
    model = load_mlp(run_dir)

    def planner(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec) -> tuple[np.ndarray, np.ndarray]:
        return single_plan(plan_mlp(model, history_poses_in_ego_frame_batch(scenario.ego, anchors, spec)))

    stamp = PlannerStamp(kind="mlp-baseline", planner=identity["planner"],
                         table_label=BASELINE_LABELS[identity["planner"]],
                         checkpoint_epoch=identity["config"]["epochs"], profile=None,
                         num_parameters=sum(p.numel() for p in model.parameters()))
    return planner, stamp


def evaluate_run(run_dir: str | Path, data: str | Path, options: EvalOptions = EvalOptions()) -> dict[str, Any]:
    """Score the run in `run_dir` on a split of the dataset at `data`; write `run_dir/eval.json`.

        document = evaluate_run("runs/abl/future-no-intent", "data/synth")
        document["metrics"]["ade_m"]["mean"]

    A scoring that writes holds the directory's lock (`tiwm_bench.core.run_dir.owned_output_dir`)
    from before it reads the checkpoint, so it never runs beside a training run or another eval of
    the same directory. Checkpoints are read safely (`tiwm_bench.core.checkpoint.load_checkpoint`):
    a file that is not a tiwm checkpoint is refused with one line, and nothing in it runs.

    Args:
        run_dir: a TIWM run (`tiwm-bench run`) or an MLP-baseline run directory.
        data: dataset directory (raster cache used when built, else rasterized on the fly).
        options: split, checkpoint, device, loader settings, whether to write (`EvalOptions`).

    Returns:
        the eval.json document (see `EVAL_FORMAT`).

    Raises:
        OutputDirError: not a run directory, an unusable run.json, a missing checkpoint or a file
            that is not a tiwm checkpoint; with `write`, another process holds the directory.
        MetricInputError: the split has no samples.
    """
    run_dir = Path(run_dir)
    read_run_json(run_dir)  # before the lock: a directory that is not a run gets no lock file
    dataset = open_dataset(data)
    dev = torch_device(options.device) or torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with owned_output_dir(run_dir) if options.write else nullcontext() as owned:
        identity = _checked_identity(run_dir, read_run_json(run_dir))  # again, under the lock
        if identity["format"] == TIWM_RUN_FORMAT:
            planner, stamp = _tiwm_planner(run_dir, identity, dataset.path, options, dev)
            config = {"model_config": identity["model_config"], "train_config": identity["train_config"]}
        else:
            planner, stamp = _mlp_planner(run_dir, identity)
            config = identity["config"]
        document, scores = _score(planner, dataset, options.split, options.spec, stamp)
        document.update({"run_dir": str(run_dir), "seed": identity["seed"],
                         "trained_on": identity["dataset"]["content_hash"], "config": config})
        if owned is not None:
            checkpoint = options.checkpoint
            name = EVAL_FILE if checkpoint is None else f"eval-epoch-{checkpoint:03d}.json"
            _write_eval(run_dir / name, document, scores, owned)
    return document


#: The run.json fields that scoring reads, by run format, and their types.
_RUN_FIELDS: Final[dict[str, dict[str, type]]] = {
    TIWM_RUN_FORMAT: {"variant": dict, "profile": str, "model_config": dict, "train_config": dict, "dataset": dict},
    MLP_RUN_FORMAT: {"planner": str, "config": dict, "dataset": dict},
}


def _checked_identity(run_dir: Path, identity: dict[str, Any]) -> dict[str, Any]:
    """`identity` if it has the fields scoring reads (`_RUN_FIELDS`), else a one-line OutputDirError."""
    path = run_dir / RUN_FILE
    fields = _RUN_FIELDS.get(identity["format"]) if isinstance(identity["format"], str) else None
    if fields is None:
        raise OutputDirError(f"{path}: unknown run format {identity['format']!r}")
    for name, kind in fields.items():
        if not isinstance(identity.get(name), kind):
            raise OutputDirError(f"{path}: not a usable tiwm run file (field {name!r} missing or not a "
                                 f"{kind.__name__})")
    seed = identity.get("seed")
    if not isinstance(identity["dataset"].get("content_hash"), str) or not (
            seed is None or isinstance(seed, int) and not isinstance(seed, bool)):
        raise OutputDirError(f"{path}: not a usable tiwm run file (dataset.content_hash or seed)")
    if identity["format"] == MLP_RUN_FORMAT and (identity["planner"] not in BASELINE_LABELS
                                                   or not isinstance(identity["config"].get("epochs"), int)):
        raise OutputDirError(f"{path}: not a usable tiwm run file (planner or config.epochs)")
    if identity["format"] == TIWM_RUN_FORMAT and not all(
            isinstance(identity["variant"].get(key), str) for key in ("name", "table_label")):
        raise OutputDirError(f"{path}: not a usable tiwm run file (variant.name or variant.table_label)")
    if identity.get("precision", "fp32") not in PRECISIONS:
        raise OutputDirError(f"{path}: not a usable tiwm run file (precision {identity['precision']!r}; known: "
                             f"{', '.join(PRECISIONS)})")
    return identity


def _fit_on_train(fitted: FittedBaseline, data: Path, spec: SampleSpec) -> tuple[Baseline, np.ndarray]:
    """`fitted`'s baseline and parameters, fitted on the target x_m, y_m of the training split at `data`."""
    targets_xy_m = np.asarray(load_sample_poses(data, "train", spec).target_poses[..., :2], dtype=np.float64)
    parameters = fitted.fit(targets_xy_m)
    return fitted.build(parameters), parameters


def evaluate_reference(name: str, data: str | Path, *, split: SampleSplit = "val", out_dir: str | Path | None = None,
                       spec: SampleSpec = SampleSpec()) -> dict[str, Any]:
    """Score the reference planner `name` (`tiwm_bench.planners.baselines`); write `out_dir/eval.json` if given.

    A training-free baseline is scored as is. A fitted one (`FITTED_BASELINES`, e.g. mean-trajectory)
    is first fitted on the dataset's training split, whatever `split` is scored; its parameters are
    recorded in the config, their count in num_parameters, and trained_on is the dataset's hash.
    """
    fitted = FITTED_BASELINES.get(name)
    training_free = get_baseline(name) if fitted is None else None  # an unknown name fails before any reading
    dataset = open_dataset(data)
    config: dict[str, Any] = {"baseline": name, "step_s": float(spec.step_s)}
    num_parameters, trained_on = 0, None
    if training_free is not None:
        baseline = training_free
    else:
        assert fitted is not None  # a name is either training-free or fitted (get_baseline raised otherwise)
        baseline, parameters = _fit_on_train(fitted, dataset.path, spec)
        config.update({"fitted_on_split": "train", fitted.parameters_name: parameters.tolist()})
        num_parameters, trained_on = int(parameters.size), dataset.content_hash
    stamp = PlannerStamp(kind="baseline", planner=name, table_label=BASELINE_LABELS[name], checkpoint_epoch=None,
                         profile=None, num_parameters=num_parameters)
    document, scores = _score(baseline_planner(baseline), dataset, split, spec, stamp)
    document.update({"run_dir": None if out_dir is None else str(out_dir), "seed": None, "trained_on": trained_on,
                     "config": config})
    if out_dir is not None:
        with owned_output_dir(out_dir) as owned:  # after scoring: a failed scoring creates nothing
            _write_eval(Path(out_dir) / EVAL_FILE, document, scores, owned)
    return document


def _write_eval(path: Path, document: dict[str, Any], scores: SampleScores, owned: OwnedWrites) -> None:
    """The per-sample file first, then eval.json naming its digest: each atomic, so an eval.json never
    names a file that is not there, and a left-over file of an older eval is recognised by its digest.
    A file that did not exist is removed again if the other cannot be written."""
    owned.creating(samples_path(path))
    owned.creating(path)
    document["samples"] = write_samples(samples_path(path), scores)
    atomic_write_json(path, document)


def _score(planner: Planner, dataset: Dataset, split: SampleSplit, spec: SampleSpec,
           stamp: PlannerStamp) -> tuple[dict[str, Any], SampleScores]:
    try:
        scores = evaluate_planner(split_scenarios(dataset, split), planner, spec)
    except MetricInputError as exc:
        raise MetricInputError(f"{dataset.path} split {split!r}: {exc}") from None
    return {
        "format": EVAL_FORMAT, **stamp.to_dict(),
        "dataset": {"path": str(dataset.path), "content_hash": dataset.content_hash},
        "split": split, "num_samples": len(scores.scenario_ids), "protocol": _protocol(spec),
        "metrics": scores.summary(),
    }, scores


def format_eval(document: dict[str, Any]) -> list[str]:
    """An eval document (`evaluate_run`, `evaluate_reference`) as the small text table `tiwm-bench eval` prints."""
    metrics = document["metrics"]
    dataset = document["dataset"]
    lines = [f"planner   {document['planner']}"
             + (f" (epoch {document['checkpoint_epoch']}, seed {document['seed']})" if document["seed"] is not None
                else ""),
             f"dataset   {dataset['path']} (content hash {dataset['content_hash'][:12]})",
             f"split     {document['split']}, {metrics['num_samples']} samples, "
             f"top-1 by weight of {metrics['num_modes']} mode{'s' if metrics['num_modes'] != 1 else ''}",
             "",
             f"{'metric':<32} {'mean ± std [m]':>17}"]
    for field, label in METRIC_LABELS.items():
        lines.append(f"{label:<32} {metrics[field]['mean']:>8.3f} ± {metrics[field]['std']:.3f}")
    for field, label in COLLISION_LABELS.items():
        lines.append(f"{label:<32} {100.0 * metrics['collision'][field]:>8.2f} %")
    return lines
