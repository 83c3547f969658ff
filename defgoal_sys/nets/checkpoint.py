"""Checkpoint files: tensors and plain Python only, loadable with ``weights_only=True``.

A checkpoint is a ``torch.save`` zip file holding one dict::

    {
        "format": "defgoal_sys.nets.checkpoint",
        "schema_version": 2,
        "kind": "defgoalnet" | "deformernet" | "dense_predictor",
        "config": {...},          # the config's to_dict(): lists, ints, floats, str, None
        "state_dict": {name: tensor},
        "extra": {...},           # caller data: tensors and plain Python (e.g. the
                                  # optimizer state, step, RNG state, history)
        "weights_sha256": "...",  # digest of every state_dict name, dtype, shape and byte
    }

The digest is checked on load, so flipped bits inside the tensor data (which the zip
reader does not notice) also fail loudly.

Writes are atomic (temporary file in the same folder, fsync, ``os.replace``), so a reader
never sees half a file. Every way a file can be wrong raises :class:`CheckpointError`.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
import pickle
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from defgoal_sys.nets.errors import CheckpointError, ConfigError

_LOG = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "defgoal_sys.nets.checkpoint"
SCHEMA_VERSION = 2
# Version 1 (no weights digest) is read only when the caller passes allow_unverified=True
# (its weights cannot be checked); anything else is refused.
READABLE_SCHEMA_VERSIONS = (1, 2)
UNVERIFIED_SCHEMA_VERSIONS = (1,)
_REQUIRED_KEYS = ("format", "schema_version", "kind", "config", "state_dict", "extra")

# kind -> (module, model class, config class); resolved lazily to avoid import cycles.
MODEL_KINDS: dict[str, tuple[str, str, str]] = {
    "defgoalnet": ("defgoal_sys.nets.defgoalnet", "DefGoalNet", "DefGoalNetConfig"),
    "deformernet": ("defgoal_sys.nets.deformernet", "DeformerNet", "DeformerNetConfig"),
    "dense_predictor": ("defgoal_sys.nets.dense_predictor", "DensePredictor", "DensePredictorConfig"),
}

# Exceptions torch.load raises for files that are not (complete) torch checkpoints or that
# hold objects the weights-only unpickler refuses.
# Observed with torch 2.x: truncated or non-torch zip -> RuntimeError (PytorchStreamReader);
# empty file -> EOFError; text file -> KeyError (legacy-format magic number); refused or
# garbled pickle -> UnpicklingError. torch's weights-only unpickler is Python code, so a
# pickle stream with flipped bytes also surfaces as IndexError/TypeError/AttributeError/
# OverflowError/ValueError (incl. UnicodeDecodeError) from its opcode handlers.
_LOAD_ERRORS = (
    RuntimeError,
    pickle.UnpicklingError,
    EOFError,
    KeyError,
    IndexError,
    TypeError,
    AttributeError,
    OverflowError,
    ValueError,
    zipfile.BadZipFile,
)


def _classes(kind: str) -> tuple[type[nn.Module], type]:
    """Model and config classes of ``kind``."""
    module_name, model_name, config_name = MODEL_KINDS[kind]
    module = importlib.import_module(module_name)
    return getattr(module, model_name), getattr(module, config_name)


def model_kind(model: nn.Module) -> str:
    """The checkpoint kind of a model instance.

    Raises:
        CheckpointError: If the model is not one of the known network classes.
    """
    for kind in MODEL_KINDS:
        model_class, _ = _classes(kind)
        if type(model) is model_class:
            return kind
    raise CheckpointError(
        f"model: expected one of {[v[1] for v in MODEL_KINDS.values()]}, got {type(model).__name__}"
    )


def _check_plain(value: object, where: str) -> None:
    """Requires tensors and plain Python containers/scalars only (weights-only safe)."""
    if value is None or isinstance(value, (bool, int, float, str, bytes, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for position, item in enumerate(value):
            _check_plain(item, f"{where}[{position}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise CheckpointError(f"{where}: expected str or int keys, got {type(key).__name__}")
            _check_plain(item, f"{where}[{key!r}]")
        return
    raise CheckpointError(
        f"{where}: expected tensors or plain Python (None, bool, int, float, str, bytes, "
        f"list, tuple, dict), got {type(value).__name__}"
    )


def weights_digest(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over every entry's name, dtype, shape and raw bytes, in sorted name order.

    Args:
        state_dict: Name -> CPU tensor.

    Returns:
        Hex digest.
    """
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    return digest.hexdigest()


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    config: object,
    *,
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Writes a checkpoint atomically.

    Args:
        path: Destination file (its folder must exist).
        model: A :class:`DefGoalNet`, :class:`DeformerNet` or :class:`DensePredictor`.
        config: The model's config (must equal ``model.config``).
        extra: Additional tensors / plain-Python data (e.g. ``{"optimizer":
            optimizer.state_dict(), "step": 100}``).

    Raises:
        CheckpointError: If the model kind is unknown, the config does not match the model
            or ``extra`` holds anything but tensors and plain Python.
    """
    kind = model_kind(model)
    _, config_class = _classes(kind)
    if not isinstance(config, config_class) or config != model.config:
        raise CheckpointError(
            f"config: expected the model's own {config_class.__name__}, got "
            f"{type(config).__name__} {'(different values)' if isinstance(config, config_class) else ''}"
        )
    extra_dict = dict(extra or {})
    _check_plain(extra_dict, "extra")
    state_dict = {name: tensor.detach().cpu().clone() for name, tensor in model.state_dict().items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "config": config.to_dict(),
        "state_dict": state_dict,
        "extra": extra_dict,
        "weights_sha256": weights_digest(state_dict),
    }
    _atomic_torch_save(payload, Path(path))
    _LOG.info("saved %s checkpoint to %s", kind, path)


def _atomic_torch_save(payload: dict[str, Any], path: Path) -> None:
    """``torch.save`` into a temporary sibling file, fsync, then ``os.replace``."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            torch.save(payload, stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_current_umask())  # mkstemp makes 0600 files
        os.replace(temporary, path)
        temporary = None
    finally:
        if temporary is not None and os.path.exists(temporary):
            os.unlink(temporary)


def _current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def read_checkpoint(
    path: str | os.PathLike[str], expected_kind: str, *, allow_unverified: bool = False
) -> dict[str, Any]:
    """Reads and validates a checkpoint's payload without building the model.

    Args:
        path: Checkpoint file.
        expected_kind: ``"defgoalnet"``, ``"deformernet"`` or ``"dense_predictor"``.
        allow_unverified: Accept a schema-version-1 file, which has no weights digest (so
            tampered or corrupted weights go unnoticed), with a warning. By default such a
            file is refused.

    Returns:
        The payload dict (see the module docstring).

    Raises:
        CheckpointError: If the file is missing, unreadable, corrupt (including a weights
            digest mismatch), truncated, not a torch file, holds non-weights-only objects,
            lacks keys, or has the wrong format, schema version or kind, or is an unverifiable
            schema-version-1 file without ``allow_unverified``.
    """
    if expected_kind not in MODEL_KINDS:
        raise CheckpointError(f"expected_kind: expected one of {sorted(MODEL_KINDS)}, got {expected_kind!r}")
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: expected a checkpoint file, got no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except _LOAD_ERRORS as error:
        raise CheckpointError(
            f"{path}: expected a torch checkpoint readable with weights_only=True, got an "
            f"unreadable file ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        ) from error
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a checkpoint dict, got {type(payload).__name__}")
    if payload.get("schema_version") not in READABLE_SCHEMA_VERSIONS:
        raise CheckpointError(
            f"{path}: expected schema version {SCHEMA_VERSION} (readable: {list(READABLE_SCHEMA_VERSIONS)}), "
            f"got {payload.get('schema_version')!r}"
        )
    required = _REQUIRED_KEYS + (("weights_sha256",) if payload["schema_version"] >= 2 else ())
    missing = [key for key in required if key not in payload]
    if missing:
        raise CheckpointError(f"{path}: expected keys {list(required)}, missing {missing}")
    if payload["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: expected format {CHECKPOINT_FORMAT!r}, got {payload['format']!r}")
    if payload["kind"] != expected_kind:
        raise CheckpointError(f"{path}: expected kind {expected_kind!r}, got {payload['kind']!r}")
    for key in ("config", "state_dict", "extra"):
        if not isinstance(payload[key], dict):
            raise CheckpointError(f"{path}: expected {key} to be a dict, got {type(payload[key]).__name__}")
    bad = [name for name, value in payload["state_dict"].items() if not isinstance(value, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: expected tensors in state_dict, got other values at {bad[:5]}")
    if payload["schema_version"] in UNVERIFIED_SCHEMA_VERSIONS:
        if not allow_unverified:
            raise CheckpointError(
                f"{path}: expected a checkpoint with a weights digest (schema version "
                f"{SCHEMA_VERSION}), got schema version {payload['schema_version']}, whose weights "
                "cannot be verified (re-save it, or allow it explicitly: allow_unverified=True, "
                "services: --allow-unverified)"
            )
        _LOG.warning(
            "%s: schema version %s checkpoint has no weights digest; loaded UNVERIFIED as allowed",
            path,
            payload["schema_version"],
        )
    elif payload["weights_sha256"] != weights_digest(payload["state_dict"]):
        raise CheckpointError(
            f"{path}: expected weights matching their stored SHA-256, got a mismatch (corrupt file)"
        )
    return payload


def load_checkpoint(
    path: str | os.PathLike[str], expected_kind: str, *, allow_unverified: bool = False
) -> tuple[nn.Module, object, dict[str, Any]]:
    """Loads a checkpoint and rebuilds its model.

    Args:
        path: Checkpoint file written by :func:`save_checkpoint`.
        expected_kind: ``"defgoalnet"``, ``"deformernet"`` or ``"dense_predictor"``.
        allow_unverified: See :func:`read_checkpoint` (schema-version-1 files).

    Returns:
        ``(model, config, extra)``: the model in eval mode with the saved weights, its
        config object and the saved ``extra`` dict.

    Raises:
        CheckpointError: On any problem listed in :func:`read_checkpoint`, an invalid
            config, or weights that do not fit the config's model (missing, unexpected or
            mis-shaped tensors).
    """
    payload = read_checkpoint(path, expected_kind, allow_unverified=allow_unverified)
    model_class, config_class = _classes(expected_kind)
    try:
        config = config_class.from_dict(payload["config"])
    except ConfigError as error:
        raise CheckpointError(f"{path}: invalid config: {error}") from error
    model = model_class(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as error:
        detail = " ".join(str(error).split())
        raise CheckpointError(f"{path}: weights do not fit the {expected_kind} config: {detail}") from error
    model.eval()
    return model, config, payload["extra"]
