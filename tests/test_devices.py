"""The one `device` key: how it resolves, what it refuses, and the tiny chain on CUDA (run by
scripts/gpu_check.py, the check a person with a GPU runs) when this machine has CUDA."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from navllm.config import load_config
from navllm.devices import autocast, resolve_device
from navllm.validate import ConfigError, check_config

REPO = Path(__file__).resolve().parents[1]
HAS_CUDA = torch.cuda.is_available()


def test_auto_cpu_and_cuda_resolve_and_a_missing_gpu_names_the_fix():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if HAS_CUDA else "cpu")
    assert load_config(["+variant=il", "profile=tiny"]).device == "auto"  # the one top-level key
    if not HAS_CUDA:
        with pytest.raises(RuntimeError, match="device=auto or device=cpu"):
            resolve_device("cuda")
        with pytest.raises(ConfigError, match=r"device='cuda': this machine has no CUDA device. Fix: set device=auto"):
            check_config(load_config(["+variant=il", "profile=tiny", "device=cuda"]))
    with pytest.raises(ConfigError, match="device='tpu': not a device"):
        check_config(load_config(["+variant=il", "profile=tiny", "device=tpu"]))


def test_autocast_is_bf16_on_cuda_only():
    x = torch.ones(2, 2)
    with autocast(torch.device("cpu")):
        assert (x @ x).dtype == torch.float32  # nothing changes on the CPU
    if HAS_CUDA:
        y = x.cuda()
        with autocast(torch.device("cuda")):
            assert (y @ y).dtype == torch.bfloat16
        with autocast(torch.device("cuda"), enabled=False):
            assert (y @ y).dtype == torch.float32


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device: scripts/gpu_check.py runs on a GPU machine")
def test_tiny_chain_on_cuda_then_reused_on_cpu_and_bench_decode_on_cuda(tmp_path):
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "gpu_check.py"), "--keep", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=900)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert done.returncode == 0 and result["ok"], (result, done.stderr[-3000:])
    for variant in ("full", "rl_ft"):
        assert result["runs"][variant]["episodes"] == 4
    assert result["cpu_reuse"]["stages_recomputed"] == 0
    assert result["bench_decode"]["device"].startswith("cuda")
