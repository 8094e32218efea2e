"""A learned floor for the benchmark table: an MLP on the ego's past poses alone (`EgoHistoryMLP`), its
trainer (`train_mlp_baseline`, whose run directory says what it writes) and its planner (`predict_mlp`)."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from tiwm_bench.core.checkpoint import checkpoint_bytes, load_plain_file, plain_state
from tiwm_bench.core.run_dir import (
    METRICS_FILE,
    RUN_FILE,
    OwnedWrites,
    owned_output_dir,
    plan_run_dir,
    read_metrics,
    write_metrics,
)
from tiwm_bench.core.seeding import deterministic, epoch_seed
from tiwm_bench.metrics.open_loop import MetricInputError, evaluate_planning
from tiwm_bench.model.inputs import history_features
from tiwm_bench.training.epoch import TrainingError
from tiwm_data.core.checks import require_int_tuple, require_number
from tiwm_data.core.errors import ConfigError, OutputDirError, one_line
from tiwm_data.dataset.reader import open_dataset
from tiwm_data.dataset.samples import SampleSpec
from tiwm_data.raster.loader import RasterSampleDataset, SampleSplit
from tiwm_data.storage.writer import atomic_write_bytes, atomic_write_json

RUN_FORMAT: Final[str] = "tiwm-mlp-run-1"
MODEL_FORMAT: Final[str] = "tiwm-mlp-model-1"
PLANNER: Final[str] = "mlp-ego-history"
MODEL_FILE: Final[str] = "model.pt"


@dataclass(frozen=True)
class MLPEpochRecord:
    """One finished epoch of the MLP: a metrics.jsonl line (`to_dict`).

    Attributes:
        epoch: 1-based.
        train_loss: the epoch's mean SmoothL1 per sample.
        val_ade_m, val_fde_m: the MAX protocol means over the validation samples (metres).
        val: every protocol's mean and std (`PlanningMetrics.to_dict`).
        wall_s: the epoch's seconds (a wall-clock field).
    """

    epoch: int
    train_loss: float
    val_ade_m: float
    val_fde_m: float
    val: dict[str, Any]
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        """The metrics.jsonl line, one key per field."""
        return {name: getattr(self, name) for name in EPOCH_FIELDS}

    @classmethod
    def from_dict(cls, line: dict[str, Any]) -> MLPEpochRecord:
        """The record of a metrics.jsonl line.

        Raises:
            ValueError: the line does not hold exactly the fields of a record.
        """
        if set(line) != set(EPOCH_FIELDS):
            raise ValueError(f"metrics line of epoch {line.get('epoch')!r}: fields {sorted(line)}, expected "
                             f"{sorted(EPOCH_FIELDS)}")
        return cls(**line)


#: Keys of every metrics.jsonl line.
EPOCH_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in fields(MLPEpochRecord))

# A feature or target whose spread over the training split is below this (y and heading on
# straight-only data: ~1e-7) is noise; dividing by its std would blow it up on unseen samples.
_MIN_STD: Final[float] = 0.1


# --- samples ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SamplePoses:
    """The ego poses of every sample of one split, in `RasterSampleDataset`'s order.

    Attributes:
        scenario_ids: (S,) scenario of each sample.
        anchor_frames: int64 (S,) anchor frame t of each sample.
        history_poses: float32 (S, H, 3) rear-axle x_m, y_m, heading_rad at t-1.5 ... t in the ego
            frame at t (the last row is zeros).
        target_poses: float32 (S, T, 3) the same at t+0.5 ... t+3.0 s.
    """

    scenario_ids: list[str]
    anchor_frames: np.ndarray
    history_poses: np.ndarray
    target_poses: np.ndarray

    def __len__(self) -> int:
        return len(self.anchor_frames)


def load_sample_poses(path: str | Path, split: SampleSplit, spec: SampleSpec = SampleSpec()) -> SamplePoses:
    """The poses of every sample of `split` ("train", "val" or "all") of the dataset at `path`.

    Taken from `RasterSampleDataset`'s index (built from the ego and scenarios tables only, no
    raster is made), so the MLP and the TIWM variants are scored on the very same samples.

    Raises:
        ConfigError: unknown split. DatasetError: unreadable dataset, or a split with no sample.
    """
    dataset = RasterSampleDataset(path, split=split, source="onthefly", spec=spec)
    return SamplePoses(
        scenario_ids=list(dataset.scenario_ids),
        anchor_frames=dataset.anchor_frames.astype(np.int64, copy=False),
        history_poses=dataset.history_poses,
        target_poses=dataset.target_poses,
    )


# --- config ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class MLPBaselineConfig:
    """Architecture and optimisation of the ego-history MLP. Frozen; validated on construction.

    Attributes:
        hidden_widths: widths of the hidden Linear + ReLU layers, input side first (non-empty tuple).
        epochs: passes over the training split.
        batch_size: samples per AdamW step.
        learning_rate: AdamW's peak learning rate; cosine decay to `min_learning_rate` over all steps.
        min_learning_rate: where the cosine decay ends.
        weight_decay: AdamW's decoupled weight decay.
        smooth_l1_beta_m: SmoothL1's quadratic-to-linear switch on x, y, metres.
        seed: seed of the weights and of the shuffling.
    """

    hidden_widths: tuple[int, ...] = (256, 256)
    epochs: int = 30
    batch_size: int = 32
    learning_rate: float = 1e-3
    min_learning_rate: float = 0.0
    weight_decay: float = 1e-4
    smooth_l1_beta_m: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        require_int_tuple("MLPBaselineConfig.hidden_widths", self.hidden_widths)
        for name in ("epochs", "batch_size"):
            require_number(f"MLPBaselineConfig.{name}", getattr(self, name), inclusive=False, integer=True)
        for name in ("learning_rate", "smooth_l1_beta_m"):
            require_number(f"MLPBaselineConfig.{name}", getattr(self, name), inclusive=False)
        for name in ("min_learning_rate", "weight_decay"):
            require_number(f"MLPBaselineConfig.{name}", getattr(self, name))
        if self.min_learning_rate > self.learning_rate:
            raise ConfigError(f"MLPBaselineConfig.min_learning_rate: {self.min_learning_rate} exceeds "
                              f"learning_rate {self.learning_rate}")
        require_number("MLPBaselineConfig.seed", self.seed, integer=True)

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> MLPBaselineConfig:
        """The config from `asdict(config)` as it reads back from JSON (lists for tuples)."""
        fields = dict(document)
        if isinstance(fields.get("hidden_widths"), list):
            fields["hidden_widths"] = tuple(fields["hidden_widths"])
        try:
            return cls(**fields)
        except TypeError as exc:  # an unknown or missing key
            raise ConfigError(f"MLPBaselineConfig: {exc}") from None


# --- model -----------------------------------------------------------------------------------

class EgoHistoryMLP(nn.Module):
    """MLP from the ego's past poses to T future x, y.

    The planner sees no raster, no agent and no map: only the rear-axle poses at t-1.5, t-1.0 and
    t-0.5 s in the ego frame at t (the pose at t is the origin, always zero, so it is dropped).
    Every TIWM variant sees those motions too (implicitly, in the ego channel of its rasters), so a
    variant that does not beat this baseline has learned nothing from the scene. Its samples, their
    order and the frames are exactly those of `RasterSampleDataset(path, split)`; targets and plans
    are x_m, y_m at t+0.5 ... t+3.0 s in the ego frame at t (x forward, y left), as in
    `tiwm_bench.planners.baselines`.

    forward(history_poses float32 (B, H, 3)) -> float32 (B, T, 2): planned x_m, y_m at
    t+step ... t+T·step in the ego frame at t. Inputs and outputs are standardised by buffers that
    `fit_normalization` sets from the training split (so they travel in the state_dict); the
    network itself works in unit scale while the output is in metres.

    Args:
        history_frames: H, history poses per sample (the last one at t).
        future_steps: T, planned waypoints.
        hidden_widths: widths of the hidden Linear + ReLU layers.
    """

    input_mean: torch.Tensor  # buffers (see fit_normalization)
    input_std: torch.Tensor
    output_mean_m: torch.Tensor
    output_std_m: torch.Tensor

    def __init__(self, history_frames: int, future_steps: int, hidden_widths: tuple[int, ...] = (256, 256)) -> None:
        super().__init__()
        if history_frames < 2:
            raise ConfigError(f"history_frames: the MLP needs at least one pose before t, got {history_frames}")
        self.history_frames = history_frames
        self.future_steps = future_steps
        num_in, num_out = (history_frames - 1) * 4, future_steps * 2
        layers: list[nn.Module] = []
        width = num_in
        for hidden in hidden_widths:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, num_out))
        self.net = nn.Sequential(*layers)
        self.register_buffer("input_mean", torch.zeros(num_in))
        self.register_buffer("input_std", torch.ones(num_in))
        self.register_buffer("output_mean_m", torch.zeros(num_out))
        self.register_buffer("output_std_m", torch.ones(num_out))

    @torch.no_grad()
    def fit_normalization(self, history_poses: torch.Tensor, target_xy_m: torch.Tensor) -> None:
        """Set the buffers from training samples: (S, H, 3) history poses and (S, T, 2) targets."""
        features, targets = history_features(history_poses), target_xy_m.flatten(1)
        self.input_mean.copy_(features.mean(0))
        self.input_std.copy_(features.std(0, correction=0).clamp_min(_MIN_STD))
        self.output_mean_m.copy_(targets.mean(0))
        self.output_std_m.copy_(targets.std(0, correction=0).clamp_min(_MIN_STD))

    def forward(self, history_poses: torch.Tensor) -> torch.Tensor:
        x = (history_features(history_poses) - self.input_mean) / self.input_std
        out: torch.Tensor = self.net(x) * self.output_std_m + self.output_mean_m
        return out.view(-1, self.future_steps, 2)


def num_parameters(history_frames: int, future_steps: int, hidden_widths: tuple[int, ...]) -> int:
    """Trainable parameters of `EgoHistoryMLP(history_frames, future_steps, hidden_widths)`
    (counted without building it, which would draw from the global torch generator)."""
    widths = [(history_frames - 1) * 4, *hidden_widths, future_steps * 2]
    return sum(n_in * n_out + n_out for n_in, n_out in itertools.pairwise(widths))


# --- run directory ---------------------------------------------------------------------------

def _identity(config: MLPBaselineConfig, spec: SampleSpec, dataset_path: Path, content_hash: str) -> dict[str, Any]:
    """The run.json document: everything that decides the run's result (JSON-ready)."""
    return {
        "format": RUN_FORMAT,
        "planner": PLANNER,
        "config": asdict(config),
        "sample_spec": asdict(spec),
        "dataset": {"path": str(dataset_path), "content_hash": content_hash},
        "seed": config.seed,
        "epochs": config.epochs,
    }


def _epochs_done(run_dir: Path, epochs: int) -> int:
    """Finished epochs of the run in `run_dir`: `epochs` only once model.pt (written last) exists."""
    try:
        done = len(read_metrics(run_dir))
    except (OSError, ValueError):
        return 0
    return min(done, epochs) if (run_dir / MODEL_FILE).is_file() else min(done, epochs - 1)


# --- training --------------------------------------------------------------------------------

@torch.no_grad()
def _plan(model: EgoHistoryMLP, history_poses: torch.Tensor) -> np.ndarray:
    """float64 (S, T, 2) plans in one forward pass (the same pass in validation and `predict_mlp`,
    so a saved model reproduces the logged metrics exactly)."""
    was_training = model.training
    model.eval()
    out: np.ndarray = model(history_poses).double().numpy()
    model.train(was_training)
    return out


def _validate(model: EgoHistoryMLP, history_poses: torch.Tensor, target_xy_m: np.ndarray, step_s: float,
              epoch: int) -> dict[str, Any]:
    try:
        return evaluate_planning(_plan(model, history_poses), target_xy_m, step_s).to_dict()
    except MetricInputError as exc:  # non-finite plans: the weights diverged
        raise TrainingError(f"validation after epoch {epoch}: {exc}; stopped") from None


@dataclass(frozen=True)
class MLPRunResult:
    """What `train_mlp_baseline` returns.

    Attributes:
        run_dir: the run directory.
        planner: `PLANNER`.
        epochs: epochs of the run.
        num_parameters: trainable parameters of the model.
        trained: False when a complete run of this config was returned as it was.
        final: the last epoch's record.
    """

    run_dir: Path
    planner: str
    epochs: int
    num_parameters: int
    trained: bool
    final: MLPEpochRecord


def train_mlp_baseline(data: str | Path, out_dir: str | Path, config: MLPBaselineConfig = MLPBaselineConfig(),
                       overwrite: bool = False, resume: bool = False) -> MLPRunResult:
    """Train the ego-history MLP on the train split of `data`, validating on val every epoch.

        result = train_mlp_baseline("data/synth", "runs/mlp")
        result.final.val_ade_m
        pred_xy_m = predict_mlp("runs/mlp", load_sample_poses("data/synth", "val").history_poses)

    The run directory (every file written atomically):

        OUT/run.json        what defines the run: format, planner, config, sample spec, dataset path +
                            content hash, seed
        OUT/metrics.jsonl   one JSON line per epoch (`MLPEpochRecord`), rewritten after every epoch
        OUT/model.pt        written last: state_dict (normalisation buffers included), config, shapes;
                            tensors and plain data only, read with the weights-only unpickler
                            (`tiwm_bench.core.checkpoint`), anything else refused with one line

    The run holds the directory's lock (`tiwm_bench.core.run_dir.owned_output_dir`) from before its
    first write; a run refused or failed before its first epoch is logged leaves nothing behind. The
    whole split lives in memory as tensors (10 k samples of 12 floats) and is batched by index, with
    no DataLoader: the default 30 epochs take seconds on a CPU. The run is deterministic
    (`torch.use_deterministic_algorithms`, weights seeded from `seed`, epoch e shuffled by a
    generator seeded from (seed, e)): the same seed gives the same metrics.jsonl except `wall_s`.

    Args:
        data: dataset directory (only the ego and scenarios tables are read).
        out_dir: run directory (created).
        config: architecture and optimisation.
        overwrite: replace whatever run `out_dir` holds.
        resume: a complete run of this config in `out_dir` is returned as it is (no training); a
            partial one is retrained from scratch.

    Raises:
        ConfigError: both `resume` and `overwrite`. OutputDirError: `out_dir` holds another run,
        other files, or this run without `resume`/`overwrite`. TrainingError: the loss or the
        plans became non-finite. DatasetError: the dataset cannot be read or a split is empty.
    """
    if not isinstance(config, MLPBaselineConfig):
        raise ConfigError(f"config: expected an MLPBaselineConfig, got {type(config).__name__}")
    if resume and overwrite:
        raise ConfigError("resume and overwrite: pass one of them, not both")
    spec = SampleSpec()  # the loaders' default, as for every TIWM run
    run_dir = Path(out_dir)
    dataset = open_dataset(data)
    identity = _identity(config, spec, dataset.path, dataset.content_hash)
    count = num_parameters(spec.history_frames, spec.future_steps, config.hidden_widths)
    with owned_output_dir(run_dir) as owned:
        found = plan_run_dir(run_dir, identity, resume, overwrite, lambda path: _epochs_done(path, config.epochs))
        plan: Literal["fresh", "clear", "done"]
        if found == "resume":
            # A partial run is retrained from epoch 1: it takes seconds and, being deterministic, ends
            # where the interrupted run would have.
            plan = "done" if _epochs_done(run_dir, config.epochs) >= config.epochs else "clear"
        else:
            plan = found
        if plan == "done":
            line = read_metrics(run_dir)[config.epochs - 1]
            try:
                final = MLPEpochRecord.from_dict(line)
            except ValueError as exc:
                raise OutputDirError(f"{run_dir / METRICS_FILE}: {exc}; pass --overwrite to start over") from None
            return MLPRunResult(run_dir, PLANNER, config.epochs, count, trained=False, final=final)
        # every sample is read before anything is written: a dataset error leaves the directory as it was
        train_set, val_set = load_sample_poses(data, "train", spec), load_sample_poses(data, "val", spec)
        if plan == "clear":
            for name in (RUN_FILE, METRICS_FILE, MODEL_FILE):
                (run_dir / name).unlink(missing_ok=True)
        owned.creating(run_dir / RUN_FILE)
        atomic_write_json(run_dir / RUN_FILE, identity)
        with deterministic(True):  # always on CPU: this run never leaves it
            history = _train(train_set, val_set, run_dir, config, spec, owned)
    return MLPRunResult(run_dir, PLANNER, config.epochs, count, trained=True, final=history[-1])


def _train(train_set: SamplePoses, val_set: SamplePoses, run_dir: Path, config: MLPBaselineConfig,
           spec: SampleSpec, owned: OwnedWrites) -> list[MLPEpochRecord]:
    train_history = torch.from_numpy(train_set.history_poses)
    train_target = torch.from_numpy(np.ascontiguousarray(train_set.target_poses[..., :2]))
    val_history = torch.from_numpy(val_set.history_poses)
    val_target_xy_m = val_set.target_poses[..., :2].astype(np.float64)

    torch.manual_seed(config.seed)
    model = EgoHistoryMLP(spec.history_frames, spec.future_steps, config.hidden_widths)
    model.fit_normalization(train_history, train_target)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    num_samples = len(train_set)
    steps_per_epoch = math.ceil(num_samples / config.batch_size)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=steps_per_epoch * config.epochs, eta_min=config.min_learning_rate)
    generator = torch.Generator()

    history: list[MLPEpochRecord] = []
    for epoch in range(1, config.epochs + 1):
        started = time.perf_counter()
        model.train()
        generator.manual_seed(epoch_seed(config.seed, epoch))
        order = torch.randperm(num_samples, generator=generator)
        loss_sum = 0.0  # Σ loss · batch size, float64, so the epoch mean weighs every sample once
        for step, batch in enumerate(torch.split(order, config.batch_size), start=1):
            pred = model(train_history[batch])
            loss = F.smooth_l1_loss(pred, train_target[batch], beta=config.smooth_l1_beta_m)
            if not torch.isfinite(loss):
                raise TrainingError(f"non-finite loss at epoch {epoch}, step {step}/{steps_per_epoch} "
                                    f"(loss {loss.item()}); stopped")
            optimizer.zero_grad(set_to_none=True)
            torch.autograd.backward(loss)
            optimizer.step()
            scheduler.step()
            loss_sum += loss.item() * len(batch)
        val = _validate(model, val_history, val_target_xy_m, float(spec.step_s), epoch)
        history.append(MLPEpochRecord(
            epoch=epoch, train_loss=loss_sum / num_samples, val_ade_m=val["ade_m"]["mean"],
            val_fde_m=val["fde_m"]["mean"], val=val, wall_s=time.perf_counter() - started,
        ))
        owned.creating(run_dir / METRICS_FILE)
        write_metrics(run_dir, [record.to_dict() for record in history])
        owned.keep()  # a partial run on record (retrained from scratch on resume)
    document = {
        "format": MODEL_FORMAT, "planner": PLANNER, "state_dict": plain_state(model.state_dict()),
        "config": asdict(config), "history_frames": spec.history_frames, "future_steps": spec.future_steps,
    }
    # last: its presence marks a complete run
    atomic_write_bytes(run_dir / MODEL_FILE, checkpoint_bytes(document))
    return history


# --- planning --------------------------------------------------------------------------------

def load_mlp(out_dir: str | Path) -> EgoHistoryMLP:
    """The trained model of the run in `out_dir`, in eval mode.

    Raises:
        OutputDirError: OUT/model.pt is missing, unreadable or not an MLP baseline model.
    """
    path = Path(out_dir) / MODEL_FILE
    what = f"{PLANNER} model (format {MODEL_FORMAT})"
    document = load_plain_file(path, what)
    if document.get("format") != MODEL_FORMAT:
        raise OutputDirError(f"{path}: not a {what}: format {document.get('format')!r}")
    state, config_fields = document.get("state_dict"), document.get("config")
    frames, steps = document.get("history_frames"), document.get("future_steps")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()) or \
            not isinstance(config_fields, dict) or not isinstance(frames, int) or not isinstance(steps, int) or \
            not all(not isinstance(n, bool) and 1 <= n <= 10_000 for n in (frames, steps)):
        raise OutputDirError(f"{path}: not a {what}: state_dict, config, history_frames or future_steps "
                             "missing or of the wrong type")
    try:
        config = MLPBaselineConfig.from_dict(config_fields)
        model = EgoHistoryMLP(frames, steps, config.hidden_widths)
        model.load_state_dict(state)
    except (ConfigError, RuntimeError, ValueError, TypeError) as exc:
        raise OutputDirError(f"{path}: not a usable {what} ({one_line(exc)})") from None
    return model.eval()


def plan_mlp(model: EgoHistoryMLP, history_poses: np.ndarray) -> np.ndarray:
    """Plan with a loaded model (`load_mlp`): history_poses (S, H, 3) -> float64 (S, T, 2), as `predict_mlp`.

    Raises:
        ConfigError: `history_poses` has the wrong shape.
    """
    poses = np.asarray(history_poses)
    if poses.ndim != 3 or poses.shape[1:] != (model.history_frames, 3):
        raise ConfigError(f"history_poses: expected shape (S, {model.history_frames}, 3), got {poses.shape}")
    return _plan(model, torch.from_numpy(np.ascontiguousarray(poses, dtype=np.float32)))


def predict_mlp(out_dir: str | Path, history_poses: np.ndarray) -> np.ndarray:
    """Plan with the model of the run in `out_dir`.

    Args:
        out_dir: a run directory written by `train_mlp_baseline`.
        history_poses: (S, H, 3) x_m, y_m, heading_rad at t-1.5 ... t in the ego frame at t, as
            `SamplePoses.history_poses` (any float dtype; computed in float32).

    Returns:
        float64 (S, T, 2): planned x_m, y_m at t+0.5 ... t+3.0 s in the ego frame at t.

    Raises:
        OutputDirError: no readable model. ConfigError: `history_poses` has the wrong shape.
    """
    return plan_mlp(load_mlp(out_dir), history_poses)
