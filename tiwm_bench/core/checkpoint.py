"""Checkpoint files that hold tensors and plain data only (`checkpoint_bytes`), the one safe way to read
them (`load_plain_file`, `load_checkpoint`), and the generators' states as plain data (`rng_states`)."""

from __future__ import annotations

import io
import random
import re
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from tiwm_data.core.errors import OutputDirError, one_line

#: Longest message part quoted from a library error.
_UNSUPPORTED_GLOBAL: Final[re.Pattern[str]] = re.compile(r"Unsupported global: GLOBAL (\S+)")
_PLAIN_SCALARS: Final[tuple[type, ...]] = (str, int, float, bool, type(None))


def plain_state(state: Mapping[str, Any]) -> dict[str, Any]:
    """A module's `state_dict()` as a plain dict (the OrderedDict and its version metadata dropped)."""
    return {str(key): value for key, value in state.items()}


def check_plain(value: Any, where: str = "") -> None:
    """Raise ValueError unless `value` is tensors and plain data only: dict (str or int keys),
    list, tuple, str, int, float, bool, None, torch.Tensor. `where` names the position in errors."""
    if isinstance(value, torch.Tensor) or type(value) in _PLAIN_SCALARS:
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if type(key) not in (str, int):
                raise ValueError(f"{where or 'the document'}: key {key!r} of type {type(key).__name__}")
            check_plain(item, f"{where}.{key}" if where else str(key))
        return
    if type(value) in (list, tuple):
        for index, item in enumerate(value):
            check_plain(item, f"{where}[{index}]")
        return
    raise ValueError(f"{where or 'the document'}: a {type(value).__module__}.{type(value).__name__}, "
                     "not a tensor or plain data")


def checkpoint_bytes(document: dict[str, Any]) -> bytes:
    """`document` as `torch.save` bytes (zip format), after checking that it is plain (`check_plain`)."""
    check_plain(document)
    buffer = io.BytesIO()
    torch.save(document, buffer)
    return buffer.getvalue()


def _refusal(path: Path, what: str, exc: BaseException) -> str:
    """The one-line reason why the weights-only loader refused `path`."""
    found = _UNSUPPORTED_GLOBAL.search(str(exc))
    if found is not None:
        return (f"{path}: refused, not a {what}: it holds {found.group(1)}, which is not a tensor or plain "
                "data (an older, unsafe tiwm checkpoint format or a foreign file); nothing in it was run. "
                "Retrain the run (--overwrite) to get a checkpoint in the current format")
    return f"{path}: not a {what} (unreadable: {one_line(exc)})"


def load_plain_file(path: str | Path, what: str, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a `checkpoint_bytes` file with the weights-only unpickler and check it (`check_plain`).

        data = checkpoint_bytes({"format": ..., "model": plain_state(model.state_dict()), ...})
        document = load_plain_file(path, "training checkpoint", map_location="cpu")

    Every member of the zip archive is first checked against its CRC-32 (torch.load does not), so
    flipped bytes are an error, not other weights. `torch.load(weights_only=True)`'s restricted
    unpickler builds tensors, dicts, lists, tuples, strings, numbers, booleans and None, and refuses
    every other global, so a crafted file cannot construct objects or call functions (an
    `__reduce__` that runs `os.system` is refused before anything runs). Then `check_plain` walks
    the document once more and refuses anything else (e.g. a dtype or a `torch.Size` that the
    unpickler would also allow). Whatever is wrong with a file is an `OutputDirError` of one line
    naming the file.

    Args:
        path: the file.
        what: what the file should be, for the messages ("training checkpoint", ...).
        map_location: where tensors go (`torch.load`'s argument).

    Returns:
        The document (a dict); the caller checks its format and fields.

    Raises:
        OutputDirError: the file is missing or unreadable, not a torch zip archive (random bytes, a
            truncated file, a bare pickle), fails a CRC-32 check, holds anything but tensors and plain
            data, or is not a dict.
    """
    path = Path(path)
    try:
        with path.open("rb") as stream:
            is_zip = zipfile.is_zipfile(stream)
    except OSError as exc:
        raise OutputDirError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if not is_zip:
        raise OutputDirError(f"{path}: not a {what} (not a torch zip archive: truncated, corrupt or another kind "
                             "of file); it was not loaded")
    try:  # torch.load does not check the members' CRC-32: flipped bytes would load as other weights
        with zipfile.ZipFile(path) as archive:
            corrupt = archive.testzip()
    except (OSError, zipfile.BadZipFile, RuntimeError, NotImplementedError, EOFError, ValueError) as exc:
        raise OutputDirError(f"{path}: not a {what} (a corrupt zip archive: {one_line(exc)}); it was not loaded") \
            from None
    if corrupt is not None:
        raise OutputDirError(f"{path}: corrupt {what}: {corrupt} fails its CRC-32 check; it was not loaded")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols on stderr; the error says it all
            warnings.simplefilter("ignore")
            document = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - untrusted bytes: any failure means "not a checkpoint"
        raise OutputDirError(_refusal(path, what, exc)) from None
    if not isinstance(document, dict):
        raise OutputDirError(f"{path}: not a {what} (holds a {type(document).__name__}, not a dict)")
    try:
        check_plain(document)
    except ValueError as exc:
        raise OutputDirError(f"{path}: refused, not a {what}: {exc}") from None
    return document


# --- RNG states as plain data ----------------------------------------------------------------

def rng_states() -> dict[str, Any]:
    """The Python, numpy (legacy global) and torch generators' states as plain data (CUDA's too when present).

    Python's Mersenne Twister as its 625 integers, numpy's legacy generator as its 624 keys in an
    int64 tensor plus position and Gaussian cache, torch's (and each CUDA device's) as the
    ByteTensor it already is. The round trip through `restore_rng_states` is exact, so a resumed run
    draws the same numbers as an uninterrupted one.
    """
    version, internal, gauss_next = random.getstate()
    algorithm, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    states: dict[str, Any] = {
        "python": {"version": int(version), "state": [int(v) for v in internal], "gauss_next": gauss_next},
        "numpy": {"algorithm": str(algorithm), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        states["cuda"] = list(torch.cuda.get_rng_state_all())
    return states


def restore_rng_states(states: Any) -> None:
    """Set the generators from `rng_states()`'s document (CUDA's only on as many devices as saved).

    Raises:
        ValueError: `states` is not such a document (the generators may then be partly set).
    """
    try:
        python, numpy_state = states["python"], states["numpy"]
        internal = tuple(int(v) for v in python["state"])
        gauss_next = python["gauss_next"]
        if gauss_next is not None and not isinstance(gauss_next, float):
            raise TypeError("python gauss_next is not a float or None")
        keys = numpy_state["keys"]
        if not isinstance(keys, torch.Tensor) or not isinstance(states["torch"], torch.Tensor):
            raise TypeError("numpy keys and the torch state must be tensors")
        random.setstate((int(python["version"]), internal, gauss_next))
        np.random.set_state((str(numpy_state["algorithm"]), keys.cpu().numpy().astype(np.uint32),
                             int(numpy_state["pos"]), int(numpy_state["has_gauss"]),
                             float(numpy_state["cached_gaussian"])))
        torch.set_rng_state(states["torch"].cpu())
        cuda = states.get("cuda")
        if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([state.cpu() for state in cuda])
    except (KeyError, TypeError, ValueError, IndexError, RuntimeError, AttributeError) as exc:
        raise ValueError(f"rng states: {one_line(exc)}") from None


# --- training checkpoints ------------------------------------------------------------------

#: 2: tensors and plain data only (RNG states included), read with weights_only=True.
CHECKPOINT_FORMAT: Final[str] = "tiwm-checkpoint-2"
#: Formats this version refuses with a message to retrain (1 held numpy objects: unpickled unsafely).
OLD_CHECKPOINT_FORMATS: Final[frozenset[str]] = frozenset({"tiwm-checkpoint-1"})
CHECKPOINT_DIR: Final[str] = "checkpoints"
LAST_CHECKPOINT: Final[str] = "last.pt"
#: The name of a per-epoch checkpoint (`checkpoint_name`).
CHECKPOINT_FILE: Final[re.Pattern[str]] = re.compile(r"epoch-\d{3,}\.pt")
#: Every field of a checkpoint and its type (checked on load).
_CHECKPOINT_FIELDS: Final[dict[str, type | tuple[type, ...]]] = {
    "format": str, "epoch": int, "model": dict, "optimizer": dict, "scheduler": dict, "rng": dict,
    "intent_target": (dict, type(None)), "metrics": list, "variant": str, "profile": str, "model_config": dict,
    "train_config": dict,
}


def checkpoint_name(epoch: int) -> str:
    """File name of the checkpoint written after `epoch` (1-based): epoch-001.pt, …"""
    return f"epoch-{epoch:03d}.pt"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by `tiwm_bench.training.train.train_variant`, safely (`load_plain_file`).

    Returns:
        The checkpoint: every field of `_CHECKPOINT_FIELDS`, of its type; "model" maps names to
        tensors and "metrics" holds one dict per epoch up to "epoch".

    Raises:
        OutputDirError: missing, unreadable, not a tiwm checkpoint of `CHECKPOINT_FORMAT` (random
            bytes, truncated, a foreign pickle, an older format); one line naming the file.
    """
    path = Path(path)
    what = "tiwm training checkpoint"
    checkpoint = load_plain_file(path, what, map_location)
    found = checkpoint.get("format")
    if found in OLD_CHECKPOINT_FORMATS:
        raise OutputDirError(f"{path}: a checkpoint of the older, unsafe format {found}, which this version does "
                             f"not load (it reads {CHECKPOINT_FORMAT}); retrain the run (--overwrite)")
    if found != CHECKPOINT_FORMAT:
        raise OutputDirError(f"{path}: not a {what} (format {found!r}, expected {CHECKPOINT_FORMAT!r})")
    for name, kind in _CHECKPOINT_FIELDS.items():
        value = checkpoint.get(name)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise OutputDirError(f"{path}: not a {what} (field {name!r} is missing or not a "
                                 f"{getattr(kind, '__name__', 'dict or None')})")
    epoch, metrics = checkpoint["epoch"], checkpoint["metrics"]
    if epoch < 1 or len(metrics) != epoch or not all(isinstance(line, dict) for line in metrics):
        raise OutputDirError(f"{path}: not a {what} (epoch {epoch} with {len(metrics)} metrics lines)")
    for name in ("model", "intent_target"):
        state = checkpoint[name] or {}
        if not all(isinstance(value, torch.Tensor) for value in state.values()):
            raise OutputDirError(f"{path}: not a {what} (field {name!r} holds more than tensors)")
    return checkpoint
