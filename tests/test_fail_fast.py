"""Bad input fails before any stage runs: exit 2, one line naming the key, the value and the fix,
no traceback, and nothing left behind (no MLflow store, no cache entry, no `.partial`)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

BAD_INPUTS = [
    (["+variant=full", "model.mix_weight=1.5"], "model.mix_weight=1.5"),
    (["+variant=il", "eval.episodes=-1"], "eval.episodes=-1"),
    (["+variant=il", "eval.episodes=1000"], "eval.episodes=1000"),
    (["+variant=full", "models/llm=hf", "llm.path=/nonexistent"], "llm.path='/nonexistent': no such directory"),
    (["+variant=full", "models/llm=hf"], "llm.path=None"),
    (["+variant=full", "models/obs_encoder=blip2", "obs_encoder.path=/nonexistent"],
     "obs_encoder.path='/nonexistent'"),
    (["+variant=il", "device=cuda:7"], "device='cuda:7'"),
    (["+variant=il", "training.il.updates=0"], "training.il.updates=0"),
    (["+variant=il", "llm=hf"], "models/llm=hf"),
    (["profile=tiny"], "+variant=NAME"),
    (["+variant=il", "sim.splits.test.seed_offset=1"], "sim.splits.test.seed_offset=1"),  # shares train homes
    (["+variant=semexp", "eval.mode=sampled"], "eval.mode='sampled'"),
]


def assert_one_line_naming(stderr: str, names: str) -> None:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("navllm: config error: ") and names in lines[0], lines
    assert "Fix:" in lines[0] or "models/llm=hf" in lines[0] or "must be" in lines[0]


# In process, through the check `python -m navllm.run` makes once Hydra has composed (a launch
# costs ~9 s of imports and composing; the CLI path itself is the test below).
@pytest.mark.parametrize("overrides,names", BAD_INPUTS, ids=lambda x: " ".join(x) if isinstance(x, list) else None)
def test_bad_input_fails_in_one_line_and_leaves_nothing(overrides, names, tmp_path, capsys, monkeypatch):
    from navllm.config import load_config
    from navllm.run import check_or_exit

    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    cfg = load_config(["profile=tiny", *overrides, f"cache_dir={tmp_path}/cache",
                       f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"])
    with pytest.raises(SystemExit) as stopped:
        check_or_exit(cfg)
    assert stopped.value.code == 2
    assert_one_line_naming(capsys.readouterr().err, names)
    assert not (tmp_path / "cache").exists() and not (tmp_path / "mlflow.db").exists()


# A wrong type fails already at composition (every group has a schema): `load_config`, which
# navllm.ablate, the tools and the benches compose with, raises the same one-line ConfigError.
WRONG_TYPES = [
    (["+variant=il", "eval.episodes=abc"], "eval.episodes='abc'"),
    (["+variant=il", "sim.max_steps=1.5"], "sim.max_steps=1.5"),
    (["+variant=il", "training.il.updatez=3"], "training.il.updatez: no such key"),
]


@pytest.mark.parametrize("overrides,names", WRONG_TYPES, ids=lambda x: " ".join(x) if isinstance(x, list) else None)
def test_a_wrong_type_fails_at_composition_in_one_line(overrides, names, capsys, monkeypatch):
    from navllm.config import load_config
    from navllm.validate import exit_on_config_error

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    with pytest.raises(SystemExit) as stopped:
        exit_on_config_error(lambda: load_config(["profile=tiny", *overrides]))
    assert stopped.value.code == 2
    assert_one_line_naming(capsys.readouterr().err, names)


def test_the_cli_fails_in_one_line_and_leaves_nothing(tmp_path):
    overrides, names = BAD_INPUTS[0]
    proc = subprocess.run(
        [sys.executable, "-m", "navllm.run", "profile=tiny", *overrides, f"cache_dir={tmp_path}/cache",
         f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "0"},
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert_one_line_naming(proc.stderr, names)
    assert not (tmp_path / "cache").exists() and not (tmp_path / "mlflow.db").exists()


def test_the_full_traceback_is_one_variable_away(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "navllm.run", "+variant=il", "profile=tiny", "eval.episodes=0",
         f"cache_dir={tmp_path}/cache"],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "1"},
        capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "ConfigError" in proc.stderr
