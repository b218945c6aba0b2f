"""Checkpoints: a directory with ``model.safetensors`` (the weights) and ``config.json`` (the
:class:`~ocdrive_agents.policies.config.ModelConfig` that rebuilds the model, the caller's
metadata, and ``weights_sha256``: the SHA-256 of ``model.safetensors``).

:func:`save_checkpoint` writes them (each file atomically, weights first); :func:`load_checkpoint`
reads them back without pickle and fails with one clear :class:`CheckpointError` line when the
directory is incomplete, corrupt, or holds another model, when ``model.safetensors`` does not
match the checksum its ``config.json`` records (a damaged file, or weights and config of two
different saves), or when a weight is NaN or infinite (a model that cannot drive). A checkpoint
saved before checksums were recorded has none in its ``config.json``: it gets every check but
the checksum. A ``config.json`` written before a config field was renamed (``command``, now
``command_mode``: :data:`~ocdrive_agents.policies.config.RENAMED`) reads under the new name, in the
model's config and in the run's ``extra["train"]``; the shipped checkpoints are such files.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch

from ocdrive_agents.files import atomic_write, atomic_write_text
from ocdrive_agents.policies.config import CheckpointError, ModelConfig, ModelError, renamed_keys
from ocdrive_agents.policies.policy import OCDrivePolicy

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CHECKPOINT_FORMAT = "ocdrive-policy"
CHECKPOINT_VERSION = 1
CHECKSUM_KEY = "weights_sha256"
"""The key of ``config.json`` that holds the SHA-256 (hex) of ``model.safetensors``."""


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 (hex) of the bytes of the file ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_checkpoint(directory: str | os.PathLike, model: OCDrivePolicy, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``model.safetensors`` and ``config.json`` under ``directory`` (created if needed).

    ``extra`` (JSON-serialisable: epoch, metrics, dataset, ...) is stored in ``config.json`` and
    returned by :func:`load_checkpoint`. Each file is written under a temporary name and renamed,
    weights first, so a ``config.json`` always sits beside complete weights; it records their
    SHA-256, so weights and config of two different saves are told apart on load.
    """
    from safetensors.torch import save

    if not isinstance(model, OCDrivePolicy):
        raise ModelError(f"save_checkpoint saves an OCDrivePolicy, got {type(model).__name__}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    # one metadata key: safetensors writes a header's metadata in no fixed order, and the same
    # weights must give the same bytes (their SHA-256 names them in rollout records)
    blob = save(state, metadata={"model": model.config.name})
    doc = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
           "config": model.config.to_dict(), "extra": dict(extra or {}),
           CHECKSUM_KEY: hashlib.sha256(blob).hexdigest()}
    try:  # before writing anything
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"save_checkpoint: extra must be JSON-serialisable (finite numbers, str, lists, "
                         f"dicts): {exc}") from None
    atomic_write(directory / WEIGHTS_FILE, lambda p: p.write_bytes(blob))
    atomic_write_text(directory / CONFIG_FILE, text + "\n")
    return directory


def read_checkpoint_config(directory: str | os.PathLike) -> tuple[ModelConfig, dict[str, Any]]:
    """The :class:`ModelConfig` and metadata of a checkpoint, without reading its weights."""
    config, extra, _ = _read_config(Path(directory))
    return config, extra


def _read_config(directory: Path) -> tuple[ModelConfig, dict[str, Any], str | None]:
    """``config.json``: the config, the metadata and the recorded checksum (None if it has none)."""
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint {str(directory)!r} is not a directory; give the directory "
                              f"that holds {CONFIG_FILE} and {WEIGHTS_FILE}")
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(directory)!r} has no {CONFIG_FILE}; is it a checkpoint "
                              "directory written by save_checkpoint (or an unfinished one)?")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {str(path)!r} is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT or "config" not in doc:
        raise CheckpointError(f"{str(path)!r} is not an OCDrive policy config (expected format "
                              f"{CHECKPOINT_FORMAT!r} with a 'config')")
    if doc.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{str(path)!r} has format_version {doc.get('format_version')!r}; this version "
                              f"reads {CHECKPOINT_VERSION}")
    try:
        config = ModelConfig.from_dict(doc["config"])
    except (ModelError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {str(directory)!r}: bad config in {CONFIG_FILE}: {exc}") from None
    checksum = doc.get(CHECKSUM_KEY)
    if checksum is not None and not (isinstance(checksum, str) and re.fullmatch(r"[0-9a-f]{64}", checksum)):
        raise CheckpointError(f"{str(path)!r} has a {CHECKSUM_KEY} that is not a SHA-256 ({checksum!r}); "
                              "the file is damaged")
    extra = doc.get("extra") or {}
    extra = dict(extra) if isinstance(extra, dict) else {"extra": extra}
    if isinstance(extra.get("train"), dict):        # the run's TrainConfig, under today's names
        extra["train"] = renamed_keys(extra["train"])
    return config, extra, checksum


def read_checkpoint_weights(directory: str | os.PathLike,
                            verify: bool = True) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and header metadata of ``model.safetensors`` (read without pickle); with
    ``verify`` checked as :func:`verify_weights` does."""
    state, meta = _read_weights(Path(directory))
    if verify:
        verify_weights(directory, state, _read_config(Path(directory))[2])
    return state, meta


def verify_weights(directory: str | os.PathLike, state: Mapping[str, torch.Tensor], checksum: str | None) -> None:
    """Raise :class:`CheckpointError` when ``model.safetensors`` of ``directory`` does not have
    the SHA-256 ``checksum`` (skipped when None: a checkpoint saved before checksums) or when a
    floating-point tensor of ``state`` (its weights) holds a NaN or an infinity."""
    path = Path(directory) / WEIGHTS_FILE
    if checksum is not None and file_sha256(path) != checksum:
        raise CheckpointError(f"checkpoint {str(path)!r} does not match the {CHECKSUM_KEY} in its {CONFIG_FILE} "
                              "(the file is damaged, or the two files come from different saves); train it "
                              "again or restore both files")
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"checkpoint {str(path)!r} holds NaN or infinite weights ({len(bad)} tensors, "
                              f"e.g. {bad[0]}); it cannot drive, train it again or use another checkpoint")


def _read_weights(directory: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import safe_open

    path = directory / WEIGHTS_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(directory)!r} has no {WEIGHTS_FILE}")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as fh:
            meta = dict(fh.metadata() or {})
            state = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:  # safetensors raises its own SafetensorError, OSError, ValueError...
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt or not a safetensors file "
                              f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    return state, meta


def load_weights_into(model: OCDrivePolicy, state: Mapping[str, torch.Tensor], source: str,
                      saved_model: str | None = None) -> None:
    """Copy ``state`` into ``model``, or raise :class:`CheckpointError` saying how they differ."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shapes:
        problems = []
        if missing:
            problems.append(f"{len(missing)} missing (e.g. {missing[0]})")
        if unexpected:
            problems.append(f"{len(unexpected)} unexpected (e.g. {unexpected[0]})")
        if shapes:
            k = shapes[0]
            problems.append(f"{len(shapes)} of another shape (e.g. {k}: {tuple(state[k].shape)} "
                            f"vs {tuple(own[k].shape)})")
        origin = (f"; they were saved from model {saved_model!r}" if saved_model and saved_model != model.name
                  else "")
        raise CheckpointError(f"{source}: weights do not fit model {model.name!r}: {', '.join(problems)}{origin}")
    with torch.no_grad():
        for k, v in own.items():
            v.copy_(state[k])


def load_checkpoint(directory: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[OCDrivePolicy, dict[str, Any]]:
    """Rebuild a policy from a :func:`save_checkpoint` directory: ``(model, extra)``.

    The model is returned in eval mode on ``device``. Only JSON and safetensors are read; the
    weights are checked (:func:`verify_weights`) after they are found to fit the model, so weights
    of another model are reported as such.
    """
    config, extra, checksum = _read_config(Path(directory))
    state, meta = read_checkpoint_weights(directory, verify=False)
    try:
        model = OCDrivePolicy(config)
    except ModelError as exc:
        raise CheckpointError(f"checkpoint {str(directory)!r}: cannot build its model: {exc}") from None
    load_weights_into(model, state, f"checkpoint {str(directory)!r}", saved_model=meta.get("model"))
    verify_weights(directory, state, checksum)
    return model.to(device).eval(), extra


EXECUTION_FIELDS: tuple[str, ...] = ("lateral", "drop_top")
"""The :class:`ModelConfig` fields that say how a model is executed and change neither its
training nor its network: a copy of a checkpoint that changes only these is the same weights."""


def executed_copy(run: str | os.PathLike, out: str | os.PathLike, extra: Mapping[str, Any] | None = None,
                  beside: tuple[str, ...] = ("train.json",), **execution: Any) -> Path:
    """A copy of the checkpoint ``run`` in ``out`` executed as ``execution`` says (fields of
    :data:`EXECUTION_FIELDS`, e.g. ``drop_top=5``): the same weights (the same bytes, so the same
    SHA-256), its config changed there, ``extra`` added to its metadata, and the files named in
    ``beside`` (the training summary) copied where ``run`` has them. An ``out`` that already holds
    this copy (the same config and weights) is kept as it is; anything else there is replaced."""
    other = sorted(set(execution) - set(EXECUTION_FIELDS))
    if other:
        raise ModelError(f"executed_copy changes only how a model is executed ({', '.join(EXECUTION_FIELDS)}), "
                         f"not {', '.join(other)}; train another model for those")
    run, out = Path(run), Path(out)
    config, _, checksum = _read_config(run)
    wanted = config.replace(**execution)
    if (out / CONFIG_FILE).is_file():
        try:
            have, _, have_sum = _read_config(out)
            if have == wanted and have_sum == checksum and checksum is not None:
                return out
        except CheckpointError:
            pass                                                         # a damaged copy: written again
    model, meta = load_checkpoint(run)
    model.config = wanted
    save_checkpoint(out, model, extra={**meta, **dict(extra or {})})
    for name in beside:
        if (run / name).is_file():
            shutil.copy2(run / name, out / name)
    return out


def with_drop_top(run: str | os.PathLike, k: int, out: str | os.PathLike) -> Path:
    """A copy of the checkpoint ``run`` in ``out`` executed with ``drop_top=k`` (its ``k``
    top-weighted boxes dropped every frame; see :class:`~ocdrive_agents.drivers.PolicyDriver`),
    the same weights; its metadata says ``dropped_top: k``. ``k = 0`` gives the model as trained."""
    return executed_copy(run, out, extra={"dropped_top": k}, drop_top=k)


__all__ = ["WEIGHTS_FILE", "CONFIG_FILE", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CHECKSUM_KEY", "file_sha256",
           "save_checkpoint", "read_checkpoint_config", "read_checkpoint_weights", "verify_weights",
           "load_weights_into", "load_checkpoint", "EXECUTION_FIELDS", "executed_copy", "with_drop_top"]
