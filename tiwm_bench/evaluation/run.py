"""`tiwm-bench eval`: score a finished run (or a reference planner) with every metric of
`tiwm_bench.metrics.open_loop` and write the result, stamped with what produced it, as `eval.json`.

    from tiwm_bench.evaluation.run import evaluate_run
    document = evaluate_run("runs/abl/future-no-intent", "data/synth")
    document["metrics"]["ade_m"]["mean"]

eval.json (format `EVAL_FORMAT`):

    planner, kind           variant or baseline name; "tiwm", "mlp-baseline" or "baseline"
    table_label             the row label for Table I
    run_dir, checkpoint_epoch, seed, profile, num_parameters
    dataset                 {path, content_hash} of the data it was scored on; split
    trained_on              content hash of the training dataset (runs and fitted baselines)
    config                  the run's model and train configs (runs), or the baseline's parameters
                            (a fitted baseline's under its `parameters_name`, e.g. mean_xy_m)
    protocol                {step_s, future_steps, horizons_s}
    metrics                 `SampleScores.summary()`: MAX/AVG L2, ADE/FDE, minADE_K/minFDE_K, mode_accuracy,
                            speed_split (stopped / moving ADE, FDE and counts), collision
    samples                 {file, format, num_rows, num_bytes, sha256} of the per-sample scores written
                            beside it (`tiwm_bench.evaluation.scoring.samples_path`: eval-samples.parquet); only
                            in a written eval.json

A scoring that writes holds the directory's lock (`tiwm_bench.core.run_dir.owned_output_dir`) from
before it reads the checkpoint, so it never runs beside a training run or another eval of the
same directory. Checkpoints are read safely (`tiwm_bench.core.checkpoint.load_checkpoint`): a file that is
not a tiwm checkpoint is refused with one line, and nothing in it runs.
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from tiwm_bench.core.checkpoint import CHECKPOINT_DIR, LAST_CHECKPOINT, checkpoint_name, load_checkpoint
from tiwm_bench.core.labels import BASELINE_LABELS, COLLISION_LABELS, METRIC_LABELS
from tiwm_bench.core.run_dir import RUN_FILE, OwnedWrites, owned_output_dir
from tiwm_bench.evaluation.scoring import (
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
from tiwm_bench.model.inference import torch_device
from tiwm_bench.model.profiles import PRECISIONS
from tiwm_bench.planners.baselines import FITTED_BASELINES, Baseline, FittedBaseline, get_baseline
from tiwm_data.core.errors import OutputDirError, one_line
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import SampleSpec, history_poses_in_ego_frame_batch
from tiwm_data.storage.writer import atomic_write_json

EVAL_FORMAT: Final[str] = "tiwm-eval-1"
EVAL_FILE: Final[str] = "eval.json"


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
                    identity: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """The TIWM model of a training run with the weights of `checkpoint` (None: last.pt), on `device`,
    and the checkpoint it was loaded from. `identity`: the run's run.json when the caller has read (and
    checked) it already; None reads it.

    Raises:
        OutputDirError: run.json is not a tiwm training run, or the checkpoint does not fit its model.
    """
    from tiwm_bench.model.variants import VariantSpec, build_model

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


def _tiwm_planner(run_dir: Path, identity: dict[str, Any], data: Path, split: str, checkpoint: int | None,
                  device: torch.device, batch_size: int, num_workers: int) -> tuple[Any, dict[str, Any]]:
    from torch.utils.data import DataLoader

    from tiwm_bench.model.inference import DeviceSettings, predict_loader
    from tiwm_data.raster.loader import RasterSampleDataset

    model, state = load_tiwm_model(run_dir, checkpoint, device, identity)
    config = model.config
    dataset = RasterSampleDataset(data, split=split)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    # The run's own precision (bf16 runs validated under autocast while training), on any device.
    settings = DeviceSettings(device, precision=identity.get("precision", "fp32"))
    predictions = predict_loader(model, loader, config.input_size_px, device, settings=settings)
    planner = lookup_planner([dataset.scenario_ids[i] for i in predictions.index],
                             dataset.anchor_frames[predictions.index], predictions.modes_xy_m,
                             predictions.mode_weights)
    stamp = {
        "kind": "tiwm", "planner": identity["variant"]["name"], "table_label": identity["variant"]["table_label"],
        "checkpoint_epoch": int(state["epoch"]), "profile": identity["profile"],
        "num_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "raster_source": dataset.source,
    }
    if settings.precision != "fp32":  # as run.json: fp32 eval files stay as they were
        stamp["precision"] = settings.precision
    return planner, stamp


def _mlp_planner(run_dir: Path, identity: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    from tiwm_bench.training.mlp_baseline import load_mlp, plan_mlp

    model = load_mlp(run_dir)

    def planner(scenario, anchors, spec):
        return single_plan(plan_mlp(model, history_poses_in_ego_frame_batch(scenario.ego, anchors, spec)))

    stamp = {"kind": "mlp-baseline", "planner": identity["planner"],
             "table_label": BASELINE_LABELS[identity["planner"]], "checkpoint_epoch": identity["config"]["epochs"],
             "profile": None, "num_parameters": sum(p.numel() for p in model.parameters())}
    return planner, stamp


def evaluate_run(run_dir: str | Path, data: str | Path, *, split: str = "val", checkpoint: int | None = None,
                 device: str | torch.device | None = None, batch_size: int = 64, num_workers: int = 0,
                 write: bool = True, spec: SampleSpec = SampleSpec()) -> dict[str, Any]:
    """Score the run in `run_dir` on `split` of the dataset at `data`; write `run_dir/eval.json`.

    Args:
        run_dir: a TIWM run (`tiwm-bench run`) or an MLP-baseline run directory.
        data: dataset directory (raster cache used when built, else rasterized on the fly).
        split: "val", "train" or "all".
        checkpoint: epoch whose checkpoint to score (None: the last one).
        device: torch device (None: cuda when available).
        write: write eval.json into the run directory (checkpoint None only: an older epoch's score
            goes to eval-epoch-NNN.json).

    Raises:
        OutputDirError: not a run directory, an unusable run.json, a missing checkpoint or a file
            that is not a tiwm checkpoint; with `write`, another process holds the directory.
        MetricInputError: the split has no samples.
    """
    run_dir = Path(run_dir)
    read_run_json(run_dir)  # before the lock: a directory that is not a run gets no lock file
    dataset = open_dataset(data)
    dev = torch_device(device) or torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with owned_output_dir(run_dir) if write else nullcontext() as owned:
        identity = _checked_identity(run_dir, read_run_json(run_dir))  # again, under the lock
        if identity["format"] == "tiwm-run-1":
            planner, stamp = _tiwm_planner(run_dir, identity, dataset.path, split, checkpoint, dev, batch_size,
                                           num_workers)
            config = {"model_config": identity["model_config"], "train_config": identity["train_config"]}
        else:
            planner, stamp = _mlp_planner(run_dir, identity)
            config = identity["config"]
        document, scores = _score(planner, dataset, split, spec, stamp)
        document.update({"run_dir": str(run_dir), "seed": identity["seed"],
                         "trained_on": identity["dataset"]["content_hash"], "config": config})
        if owned is not None:
            name = EVAL_FILE if checkpoint is None else f"eval-epoch-{checkpoint:03d}.json"
            _write_eval(run_dir / name, document, scores, owned)
    return document


#: The run.json fields that scoring reads, by run format, and their types.
_RUN_FIELDS: Final[dict[str, dict[str, type]]] = {
    "tiwm-run-1": {"variant": dict, "profile": str, "model_config": dict, "train_config": dict, "dataset": dict},
    "tiwm-mlp-run-1": {"planner": str, "config": dict, "dataset": dict},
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
    if identity["format"] == "tiwm-mlp-run-1" and (identity["planner"] not in BASELINE_LABELS
                                                   or not isinstance(identity["config"].get("epochs"), int)):
        raise OutputDirError(f"{path}: not a usable tiwm run file (planner or config.epochs)")
    if identity["format"] == "tiwm-run-1" and not all(
            isinstance(identity["variant"].get(key), str) for key in ("name", "table_label")):
        raise OutputDirError(f"{path}: not a usable tiwm run file (variant.name or variant.table_label)")
    if identity.get("precision", "fp32") not in PRECISIONS:
        raise OutputDirError(f"{path}: not a usable tiwm run file (precision {identity['precision']!r}; known: "
                             f"{', '.join(PRECISIONS)})")
    return identity


def _fit_on_train(fitted: FittedBaseline, data: Path, spec: SampleSpec) -> tuple[Baseline, np.ndarray]:
    """`fitted`'s baseline and parameters, fitted on the target x_m, y_m of the training split at `data`."""
    from tiwm_bench.training.mlp_baseline import load_sample_poses

    targets_xy_m = np.asarray(load_sample_poses(data, "train", spec).target_poses[..., :2], dtype=np.float64)
    parameters = fitted.fit(targets_xy_m)
    return fitted.build(parameters), parameters


def evaluate_reference(name: str, data: str | Path, *, split: str = "val", out_dir: str | Path | None = None,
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
    stamp = {"kind": "baseline", "planner": name, "table_label": BASELINE_LABELS[name], "checkpoint_epoch": None,
             "profile": None, "num_parameters": num_parameters}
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


def _score(planner: Any, dataset: Any, split: str, spec: SampleSpec,
           stamp: dict[str, Any]) -> tuple[dict[str, Any], SampleScores]:
    try:
        scores = evaluate_planner(split_scenarios(dataset, split), planner, spec)
    except MetricInputError as exc:
        raise MetricInputError(f"{dataset.path} split {split!r}: {exc}") from None
    return {
        "format": EVAL_FORMAT, **stamp,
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
