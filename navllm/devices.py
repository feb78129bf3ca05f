"""The one device of a run: the top-level `device` key (auto | cpu | cuda | cuda:N), resolved here.

Every stage that computes (IL, PPO / DD-PPO, RL-FT, the observation encoder's pretraining,
the LLM's fine-tuning and every evaluated agent) takes `resolve_device(cfg.device)`. The key is
kept out of stage keys (like `threads`): a stage computed on the GPU is reused on the CPU and
the other way round. The README says where the two are not bit-equal.

`autocast(device, enabled)` is the LLM's mixed precision: bf16 autocast on CUDA when
`llm.autocast` is true, nothing on the CPU (bf16 matmuls on CPU are slower and change results).
It imports nothing of navllm, so any package may use it.
"""
from __future__ import annotations

import contextlib

import torch

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """`auto` -> CUDA when present, else the CPU; `cpu`, `cuda`, `cuda:N` as named. navllm.validate
    rejects a CUDA device this machine lacks before any stage runs; this raises the same for
    callers that skip the check."""
    if isinstance(name, torch.device):
        return name
    name = str(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device={name!r} but this machine has no CUDA device; set device=auto or device=cpu")
    device = torch.device(name)
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device={name!r} is not one of {DEVICE_CHOICES}")
    return device


def autocast(device: torch.device, enabled: bool = True):
    """bf16 autocast on CUDA (when enabled), a no-op context elsewhere."""
    if enabled and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()
