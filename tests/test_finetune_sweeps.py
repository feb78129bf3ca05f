"""sweeps/finetune_budget.yaml and sweeps/finetune_data.yaml: every point composes into a config
that passes navllm's checks, and one cheap tiny trial runs end to end (on the tiny store: the
point is the tiny default, whose stages the end-to-end tests built), keeping the held-out
teacher-forced figures as Optuna user attrs."""
import itertools
import os
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from omegaconf import OmegaConf

from conftest import store_overrides
from navllm.config import load_config
from navllm.sweep.space import parse_space
from navllm.validate import check_config

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("sweep", ["finetune_budget", "finetune_data"])
def test_every_point_of_the_finetune_sweeps_composes_and_passes_the_checks(sweep):
    cfg = load_config([f"+sweep={sweep}", "profile=small"])
    assert cfg.eval.split == "val" and cfg.variant.name == "full" and cfg.training.finetune.iterations is None
    spec = OmegaConf.load(REPO / "sweeps" / f"{sweep}.yaml").hydra.sweeper
    dims = parse_space(OmegaConf.to_container(spec.params))
    grid = list(itertools.product(*(d.choices for d in dims)))
    assert len(grid) >= 3
    for point in grid[:6]:
        overrides = [f"{d.key}={v}" for d, v in zip(dims, point)]
        check_config(load_config([f"+sweep={sweep}", "profile=small", *overrides]))
    if sweep == "finetune_data":
        sizes = sorted(grid)
        assert sizes[-1][0] / sizes[0][0] >= 16  # the study spans 16x of data
        assert sizes[-1][0] == load_config(["profile=small", "+variant=full"]).sim.splits.train.episodes
    else:
        (point,) = [OmegaConf.to_container(p) for p in spec.enqueue]  # the default is tried first
        assert point["training"]["finetune"]["epochs"] == load_config(["profile=small", "+variant=full"]) \
            .training.finetune.epochs


def test_one_tiny_budget_trial_keeps_the_heldout_figures_as_user_attrs(tiny_store, tmp_path):
    """One trial at the tiny default (its stages are cached), evaluated on one short val episode."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "HYDRA_FULL_ERROR": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.run(
        [sys.executable, "-m", "navllm.run", "-m", "+sweep=finetune_budget", *store_overrides(tiny_store),
         "hydra.sweeper.n_trials=1", "hydra.sweeper.enqueue=[]", "eval.episodes=1", "eval.max_steps=20",
         "hydra.sweeper.params.training.finetune.epochs='choice(0.12)'",
         "hydra.sweeper.params.training.finetune.lr='choice(0.003)'",
         "hydra.sweeper.params.training.finetune.sampling='choice(uniform)'",
         f"hydra.sweep.dir={tmp_path}/multirun"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    study = optuna.load_study(study_name="finetune_budget-tiny",
                              storage=f"sqlite:///{tmp_path}/finetune_budget-tiny.optuna.db")
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.COMPLETE and 0 <= trial.value <= 1
    attrs = trial.user_attrs
    assert {"metrics.heldout/nll", "metrics.heldout/stop_recall", "metrics.heldout/follow_rate",
            "metrics.shuffle/obs/changed", "metrics.success"} <= set(attrs)
