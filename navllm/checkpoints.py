"""The one checkpoint codec of navllm: safetensors files, never pickle.

Two kinds of file, both safetensors (named tensors + string metadata):

- weights files (`save_weights`, `load_weights`, `read_metadata`): a trainer's final output,
  e.g. `il_policy.safetensors`;
- resumable checkpoints (`save_checkpoint`, `load_checkpoint`, `latest_checkpoint`): the
  trainer's tensors plus the optimizer state and the step, one file per save, named
  `checkpoint_<step>.safetensors` in the trainer's directory; the newest `keep` are kept.

In a checkpoint the optimizer state is stored as tensors `optimizer.<param index>.<name>`
and its param groups as JSON in the metadata key `optimizer_param_groups`; the step is the
metadata key `step`. A trainer stores anything else it needs to resume (e.g. its data
order) as more metadata strings.

Every write goes to a temporary file that is renamed into place, so a killed process leaves
the previous file intact, and is deterministic: equal tensors and equal metadata give the
same bytes (safetensors writes its metadata in hash order, so the header is rewritten with
sorted keys). A file that cannot be read (e.g. truncated) raises `CheckpointError` naming it.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Mapping, NamedTuple

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save

CHECKPOINT_GLOB = "checkpoint_*.safetensors"
OPTIMIZER_PREFIX = "optimizer."
STEP_KEY = "step"
PARAM_GROUPS_KEY = "optimizer_param_groups"


class CheckpointError(ValueError):
    """A checkpoint or weights file that cannot be read; the message names the file."""


# --- weights files ------------------------------------------------------------------------


def save_weights(path: str | Path, tensors: Mapping[str, torch.Tensor],
                 metadata: Mapping[str, str] | None = None) -> Path:
    """Write `tensors` (copied to CPU) and string `metadata` to `path`, atomically."""
    path = Path(path)
    # a copy of each tensor: safetensors refuses tensors sharing memory (tied weights, views)
    cpu = {name: t.detach().cpu().contiguous().clone() for name, t in tensors.items()}
    data = _sorted_header(save(cpu, metadata=dict(metadata or {})))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def load_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file, on the CPU."""
    try:
        return load_file(str(path))
    except SafetensorError as exc:
        raise CheckpointError(_unreadable(path, exc)) from exc


def read_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a safetensors file (without reading its tensors)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except SafetensorError as exc:
        raise CheckpointError(_unreadable(path, exc)) from exc


def _unreadable(path: str | Path, exc: Exception) -> str:
    return (f"{path} is not a readable safetensors file ({exc}); it may be truncated: "
            f"delete it to start that step afresh")


def _sorted_header(data: bytes) -> bytes:
    """The same safetensors file with its JSON header written with sorted keys.

    A safetensors file is: header length (u64, little-endian), the JSON header (padded
    with spaces to a multiple of 8 bytes), the tensor data. The tensors' offsets are
    relative to the data, so rewriting the header moves nothing."""
    (length,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + length])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + data[8 + length:]


# --- resumable checkpoints ----------------------------------------------------------------


class Checkpoint(NamedTuple):
    """What `load_checkpoint` returns: the trainer's own tensors and metadata, and the step."""

    step: int
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]


def checkpoint_path(directory: str | Path, step: int) -> Path:
    return Path(directory) / f"checkpoint_{step:08d}.safetensors"


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The checkpoint with the highest step in `directory`, or None."""
    paths = sorted(Path(directory).glob(CHECKPOINT_GLOB))  # zero-padded steps sort in order
    return paths[-1] if paths else None


def remove_checkpoints(directory: str | Path, keep: int = 0) -> None:
    """Delete all checkpoints in `directory` but the newest `keep`."""
    paths = sorted(Path(directory).glob(CHECKPOINT_GLOB))
    for old in paths[:len(paths) - keep]:
        old.unlink()


def save_checkpoint(directory: str | Path, step: int, tensors: Mapping[str, torch.Tensor],
                    optimizer: torch.optim.Optimizer, metadata: Mapping[str, str] | None = None,
                    keep: int = 1) -> Path:
    """Write `checkpoint_<step>.safetensors` into `directory` (tensors, optimizer state, step
    and `metadata`), then delete older checkpoints there but the newest `keep`."""
    reserved = [name for name in tensors if name.startswith(OPTIMIZER_PREFIX)]
    reserved += [key for key in (metadata or {}) if key in (STEP_KEY, PARAM_GROUPS_KEY)]
    if reserved:
        raise ValueError(f"checkpoint names {reserved} are reserved for the optimizer and the step")
    if keep < 1:
        raise ValueError(f"keep must be >= 1 (the checkpoint just written), got {keep}")
    opt = optimizer.state_dict()
    out = dict(tensors)
    for index, state in opt["state"].items():
        for name, value in state.items():
            out[f"{OPTIMIZER_PREFIX}{index}.{name}"] = torch.as_tensor(value)
    meta = dict(metadata or {})
    meta[STEP_KEY] = str(int(step))
    meta[PARAM_GROUPS_KEY] = json.dumps(opt["param_groups"], sort_keys=True)
    path = save_weights(checkpoint_path(directory, step), out, meta)
    remove_checkpoints(directory, keep)
    return path


def load_checkpoint(path: str | Path, optimizer: torch.optim.Optimizer) -> Checkpoint:
    """Restore the optimizer of a `save_checkpoint` file in place; return the rest."""
    meta = read_metadata(path)
    if STEP_KEY not in meta or PARAM_GROUPS_KEY not in meta:
        raise CheckpointError(f"{path} is not a navllm training checkpoint (no '{STEP_KEY}' or "
                              f"'{PARAM_GROUPS_KEY}' metadata; an older format?): delete it to "
                              f"start afresh")
    state: dict[int, dict[str, torch.Tensor]] = {}
    tensors = {}
    for name, value in load_weights(path).items():
        if name.startswith(OPTIMIZER_PREFIX):
            index, key = name[len(OPTIMIZER_PREFIX):].split(".", 1)
            state.setdefault(int(index), {})[key] = value
        else:
            tensors[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta.pop(PARAM_GROUPS_KEY))})
    return Checkpoint(int(meta.pop(STEP_KEY)), tensors, meta)
