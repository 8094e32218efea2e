"""Batched TIWM inference over a raster loader: what validation during training and `tiwm-bench
eval` both run, so the two score the same predictions; and `DeviceSettings`, the path a batch takes
to the device (copy, unpack, pool, memory format, autocast), which training and validation share."""

from __future__ import annotations

from collections.abc import Collection
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader

from tiwm_bench.model.inputs import prepare_rasters
from tiwm_bench.model.profiles import PERFORMANCE_FIELDS, PerformanceConfig, Precision
from tiwm_bench.model.tiwm import TIWM
from tiwm_data.core.errors import ConfigError
from tiwm_data.raster.loader import unpack_rasters


def torch_device(device: str | torch.device | None) -> torch.device | None:
    """`device` as a torch.device (None stays None: the caller's default), or ConfigError for a
    name torch does not know or a CUDA device this machine does not have."""
    if device is None or isinstance(device, torch.device):
        return device
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device: {device!r} is not a torch device (cpu, cuda, cuda:N)") from None
    if parsed.type == "cuda" and (not torch.cuda.is_available()
                                  or (parsed.index or 0) >= torch.cuda.device_count()):
        raise ConfigError(f"device: {device!r}, but this machine has "
                          f"{torch.cuda.device_count()} CUDA device(s) torch can use")
    return parsed


def channels_last_frames(frames: torch.Tensor) -> torch.Tensor:
    """(..., C, H, W) with the same values, laid out with C innermost in memory: for 4-D tensors
    `torch.channels_last`, and for (B, F, C, H, W) a layout whose `flatten(0, 1)` is a
    channels-last view."""
    return frames.movedim(-3, -1).contiguous().movedim(-1, -3)


def _native_bf16() -> bool:
    """Whether the current GPU computes bf16 natively (torch releases without `including_emulation`
    give their plain answer)."""
    try:
        return bool(torch.cuda.is_bf16_supported(including_emulation=False))
    except TypeError:
        return bool(torch.cuda.is_bf16_supported())


@dataclass(frozen=True)
class DeviceSettings:
    """A `PerformanceConfig` as it applies on one device (`resolve`): what the training step and
    validation do with each batch.

    Attributes:
        device: where the model runs.
        precision: "bf16" (autocast, CUDA only) or "fp32".
        channels_last: frames (and the model's weights, `prepare_model`) in channels-last memory.
        packed: the loader's rasters arrive bit-packed along W (`RasterSampleDataset(packed=True)`)
            and are unpacked after the copy to the device.
        compile: torch.compile the training step.
    """

    device: torch.device
    precision: Precision = "fp32"
    channels_last: bool = False
    packed: bool = False
    compile: bool = False

    @classmethod
    def resolve(cls, config: PerformanceConfig, device: torch.device,
                explicit: Collection[str] = ()) -> DeviceSettings:
        """`config` as it applies on `device`.

        On CUDA every setting is as `config` says (bf16 only on GPUs that compute it natively,
        compute capability 8.0 and up, not emulated, unless "precision" is `explicit`). On any
        other device every setting is off (fp32, contiguous, unpacked, eager: CPU results do not
        depend on the profile's settings) except the `PerformanceConfig` fields named in
        `explicit`, the ones a user set on purpose (`tiwm-bench run --channels-last`): those apply
        as given everywhere, bf16 on CPU as CPU autocast.
        """
        unknown = sorted(set(explicit) - set(PERFORMANCE_FIELDS))
        if unknown:
            raise ConfigError(f"performance settings: unknown {', '.join(unknown)}; known: "
                              f"{', '.join(PERFORMANCE_FIELDS)}")
        if device.type == "cuda":
            on = dict.fromkeys(PERFORMANCE_FIELDS, True)
            native = "precision" in explicit or _native_bf16()
        else:
            on = {name: name in explicit for name in PERFORMANCE_FIELDS}
            native = True
        bf16 = on["precision"] and config.precision == "bf16" and native
        return cls(device, "bf16" if bf16 else "fp32", on["channels_last"] and config.channels_last,
                   on["packed_transfer"] and config.packed_transfer, on["compile"] and config.compile)

    def autocast(self) -> AbstractContextManager[None]:
        """The context the forward passes run in: bf16 autocast, or nothing for fp32."""
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def prepare_model(self, model: TIWM) -> TIWM:
        """`model` on the device, its convolution weights in channels-last memory where set."""
        model = model.to(self.device)
        if self.channels_last:  # Module.to converts the 4-D parameters and buffers (the torch stubs omit the keyword)
            model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        return model

    def to_device(self, tensor: torch.Tensor) -> torch.Tensor:
        """`tensor` on the device, copied non-blocking; on a GPU, host memory that is not pinned
        (an index made from numpy) goes through a pinned copy first, so that the transfer does not
        wait for the work queued on the device. On CPU: `tensor` itself."""
        if self.device.type == "cuda" and tensor.device.type == "cpu" and not tensor.is_pinned():
            tensor = tensor.pin_memory()
        return tensor.to(self.device, non_blocking=True)

    def frames(self, rasters: torch.Tensor, input_size_px: int, crop_px: int | None = None,
               pick: torch.Tensor | tuple[slice, ...] | None = None) -> torch.Tensor:
        """Loader rasters (host memory, pinned where the loader pins) -> encoder-ready float32
        frames on the device (`prepare_rasters`) of `rasters[pick]` (positions along dim 0, or
        slices; None: all).

        On CPU `pick` indexes the host tensor (the copy to the device is a no-op); on a GPU the
        whole pinned batch is copied non-blocking (one contiguous transfer) and picked on the
        device. Then the frames are unpacked (`packed`) and laid out channels-last (`channels_last`).
        """
        if self.device.type == "cpu":
            raw = (rasters if pick is None else rasters[pick]).to(self.device, non_blocking=True)
        else:
            raw = self.to_device(rasters)
            if isinstance(pick, torch.Tensor):
                raw = raw[self.to_device(pick)]
            elif pick is not None:
                raw = raw[pick]
        if self.packed:
            raw = unpack_rasters(raw)
        frames = prepare_rasters(raw, input_size_px, crop_px)
        return channels_last_frames(frames) if self.channels_last else frames


@dataclass(frozen=True)
class LoaderPredictions:
    """Predictions for every sample of a loader, in loader order.

    Attributes:
        index: int64 (S,) the dataset index of each sample (the loader's "index" field).
        modes_xy_m: float64 (S, K, T, 2) every mode's rear-axle x_m, y_m in the ego frame at t.
        mode_weights: float64 (S, K) softmax of the mode logits.
        target_xy_m: float64 (S, T, 2) the logged future (the loader's target poses).
        history_poses: float64 (S, F, 3) the ego's past poses (the loader's history poses).
        belief_tokens: float32 (S, N·D) T_t flattened, with `with_tokens` (else None).
    """

    index: np.ndarray
    modes_xy_m: np.ndarray
    mode_weights: np.ndarray
    target_xy_m: np.ndarray
    history_poses: np.ndarray
    belief_tokens: np.ndarray | None = None

    def best_mode_xy_m(self) -> np.ndarray:
        """(S, T, 2): the highest-weight mode of each sample (the MAX protocol's plan)."""
        best: np.ndarray = self.modes_xy_m[np.arange(len(self.index)), self.mode_weights.argmax(axis=1)]
        return best


@torch.no_grad()
def predict_loader(model: TIWM, loader: DataLoader[dict[str, torch.Tensor]], input_size_px: int, device: torch.device,
                   with_tokens: bool = False, settings: DeviceSettings | None = None) -> LoaderPredictions:
    """Run `model` in eval mode over `loader` (frames t-1.5 … t only; t+0.5 s is not read).

    `settings` (None: fp32, unpacked rasters, on `device`) is the training run's, so that
    validation sees its batches as the training step does; its device must be `device`.
    Predictions are float64 whatever the precision.
    """
    settings = DeviceSettings(device) if settings is None else settings
    if settings.device != device:
        raise ValueError(f"predict_loader: settings for {settings.device}, device {device}")
    was_training = model.training
    model.eval()
    index, modes, weights, targets, history, tokens = [], [], [], [], [], []
    try:
        for batch in loader:
            frames = settings.frames(batch["rasters"], input_size_px, model.config.input_crop_px,
                                     pick=(slice(None), slice(None, -1)))  # t-1.5 … t
            with settings.autocast():
                out = model(frames, settings.to_device(batch["history_poses"]))
            index.append(batch["index"].numpy())
            modes.append(out.trajectories.double().cpu().numpy())
            weights.append(torch.softmax(out.mode_logits.double(), dim=1).cpu().numpy())
            targets.append(batch["target_poses"][..., :2].double().numpy())
            history.append(batch["history_poses"].double().numpy())
            if with_tokens:
                tokens.append(out.belief.flatten(1).float().cpu().numpy())
    finally:
        model.train(was_training)
    return LoaderPredictions(np.concatenate(index), np.concatenate(modes), np.concatenate(weights),
                             np.concatenate(targets), np.concatenate(history),
                             np.concatenate(tokens) if with_tokens else None)
