"""The report builder on a real MLflow store, populated by real tiny evaluation runs.

The store is filled through the pipeline's own code: `world_stage` fixes the tiny val
episodes, `eval_stage` evaluates a `RandomAgent` on them (real pybullet episodes, real
`episodes.csv` / `trajectories.json` artifacts, real tags) under several variant names,
one of them as a sweep trial and one as a failed run. The report is then built from the
store alone.
"""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import mlflow
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf, open_dict

from navllm.config import load_config
from navllm.eval.agent import RandomAgent
from navllm.report import ReportError, build_report
from navllm.report import figures as figs
from navllm.report.stats import bootstrap_mean, paired_difference
from navllm.report.store import find_mix_weight, mix_weight_of
from navllm.tracking.stage_cache import RunContext

EPISODES = 6
DEFAULT_WEIGHT = 0.5
# (variant, mix weight or None, RandomAgent seed, sweep trial?)
RUNS = [
    ("il", None, 1, False),
    ("rl", None, 2, False),
    ("full", 0.8, 3, False),
    ("full", DEFAULT_WEIGHT, 4, False),
    ("full", 0.2, 5, True),
    ("direct_action", DEFAULT_WEIGHT, 6, False),
    ("no_collision_check", DEFAULT_WEIGHT, 7, False),
]


def _world(ctx):
    from navllm import stages

    try:
        return stages.world_stage(ctx)
    except ImportError:  # navllm.sim.topdown (home previews) not written yet: same stage, no previews
        from navllm.sim.episodes import make_episodes, save_episodes
        from navllm.tracking.stage_cache import run_stage

        def compute(workdir):
            for split in ("train", "val"):
                eps = make_episodes(split, ctx.cfg.sim, seed=int(ctx.cfg.seed))
                save_episodes(workdir / stages.EPISODES_FILE.format(split=split), eps)

        return run_stage(ctx, "world", {"sim": ctx.cfg.sim, "seed": ctx.cfg.seed}, {}, compute)


def _failing_agent():
    raise RuntimeError("this eval run fails on purpose")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from navllm import stages

    tmp = tmp_path_factory.mktemp("report_store")
    uri = f"sqlite:///{tmp}/mlflow.db"
    cfg = load_config([
        "+variant=il", "profile=tiny", f"tracking.uri={uri}", f"cache_dir={tmp}/cache",
        "eval.num_envs=1", f"eval.episodes={EPISODES}", f"report.dir={tmp}/reports/tiny",
        f"report.default_mix_weight={DEFAULT_WEIGHT}",
    ])
    ctx = RunContext.from_config(cfg)
    world = _world(ctx)
    client = MlflowClient(tracking_uri=uri)
    sweep_parent = client.create_run(
        client.get_experiment_by_name("navllm-tiny").experiment_id,
        tags={"navllm.stage": "sweep", "navllm.variant": "full"}, run_name="sweep",
    ).info.run_id

    runs = {}
    for variant, weight, seed, is_trial in RUNS:
        run_cfg = cfg.copy()
        if is_trial:
            with open_dict(run_cfg):
                run_cfg.tracking.parent_run_id = sweep_parent
        agent = {"kind": "random", "seed": seed, "variant": variant, "deterministic": variant != "il"}
        if weight is not None:
            agent["mix_weight"] = weight
        if variant == "full":
            agent.update(llm="random-stand-in", trainable=["projections"])
        run_ctx = dataclasses.replace(ctx, cfg=run_cfg, variant=variant)
        out = stages.eval_stage(run_ctx, world, None, lambda s=seed: RandomAgent(s), agent)
        runs[(variant, weight, is_trial)] = out.run_id
    client.set_terminated(sweep_parent, "FINISHED")

    # The latest `full` run at the default weight failed: the report must not pick it.
    failing = {"kind": "random", "seed": 99, "variant": "full", "mix_weight": DEFAULT_WEIGHT}
    with pytest.raises(RuntimeError, match="on purpose"):
        stages.eval_stage(dataclasses.replace(ctx, variant="full"), world, None,
                            _failing_agent, failing)

    # RL's training curve, logged as PPOTrainer logs it (per update: train/frames, train/success,
    # train/episode_return), on a train_rl run the rl eval run names as its upstream
    train_rl = client.create_run(client.get_experiment_by_name("navllm-tiny").experiment_id,
                                 tags={"navllm.stage": "train_rl", "navllm.variant": "rl"}).info.run_id
    for update in range(5):
        for key, value in (("frames", 256 * (update + 1)), ("success", 0.05 * update), ("episode_return", update - 5.0)):
            client.log_metric(train_rl, f"train/{key}", value, step=update)
    client.set_terminated(train_rl, "FINISHED")
    client.set_tag(runs[("rl", None, False)], "navllm.upstream.train_rl", train_rl)

    report = build_report(cfg)
    return {"cfg": cfg, "uri": uri, "tmp": tmp, "runs": runs, "report": report, "client": client,
            "train_rl": train_rl}


def _episodes(client, run_id, tmp) -> pd.DataFrame:
    path = client.download_artifacts(run_id, "episodes.csv", str(tmp / f"check_{run_id}"))
    table = pd.read_csv(path)
    table["episode_id"] = table["episode_id"].astype(str)
    return table


def test_selection_rule(store):
    chosen = store["report"].selection.chosen
    runs = store["runs"]
    assert chosen["full"].run_id == runs[("full", DEFAULT_WEIGHT, False)]  # not 0.8, not the trial
    assert chosen["full"].run.info.status == "FINISHED"  # the later failed run is skipped
    assert chosen["il"].run_id == runs[("il", None, False)]
    for missing in ("semexp", "rl_ft", "no_ft", "consecutive_obs"):
        assert chosen[missing] is None
    weights = [p.mix_weight for p in store["report"].selection.sweep_points]
    assert weights == [0.2, 0.5, 0.8]  # sweep trial included in the figure's points


def test_three_tables_with_numbers_and_not_run(store):
    md = store["report"].markdown.read_text()
    for title in ("### Table 1", "### Table 2", "### Table 3", "### Success by goal category"):
        assert title in md
    il_row = next(line for line in md.splitlines() if line.startswith("| IL (`il`)"))
    assert "0.5980" in il_row and "0.3051" in il_row  # the paper's, labelled as such
    ours_success = store["report"].results["il"].est["success"]
    assert f"{ours_success.mean:.3f} [{ours_success.low:.3f}, {ours_success.high:.3f}]" in il_row
    semexp_row = next(line for line in md.splitlines() if line.startswith("| SemExp"))
    assert "not run: `python -m navllm.run +variant=semexp profile=tiny`" in semexp_row
    assert "python -m navllm.run +variant=consecutive_obs profile=tiny" in md
    table3 = md.split("### Table 3")[1].split("###")[0]
    assert "Collision count" in table3 and "39.7755" in table3 and "27.7615" in table3
    # Every selected run is traceable from the appendix.
    for run in store["report"].selection.chosen.values():
        if run is not None:
            assert run.run_id in md and run.tags["navllm.cache_key"] in md
    assert "`agent.llm` = `random-stand-in`" in md  # the backbone section reads the params
    sampled_note = next(line for line in md.splitlines() if "sampled their actions" in line)
    assert sampled_note.startswith("- `il` sampled"), sampled_note  # only il's run says deterministic False
    tex = store["report"].latex.read_text()
    for token in (r"\toprule", r"\midrule", r"\bottomrule", r"\usepackage{booktabs",
                  "not run", "tbl:sota_bc", "tbl:variants", "tbl:collision"):
        assert token in tex


def test_numbers_come_from_the_runs(store):
    client, tmp = store["client"], store["tmp"]
    for variant in ("il", "full", "direct_action"):
        res = store["report"].results[variant]
        table = _episodes(client, res.run.run_id, tmp)
        assert len(table) == EPISODES == res.episodes
        assert res.est["success"].mean == pytest.approx(table["success"].mean())
        assert res.est["collisions"].mean == pytest.approx(table["collisions"].mean())
        logged = client.get_run(res.run.run_id).data.metrics
        assert res.est["soft_spl"].mean == pytest.approx(logged["soft_spl"])


def test_paired_differences_on_matched_episodes(store):
    client, tmp = store["client"], store["tmp"]
    results = store["report"].results
    ours = _episodes(client, results["full"].run.run_id, tmp)
    for variant in ("direct_action", "no_collision_check", "il"):
        other = _episodes(client, results[variant].run.run_id, tmp).sample(frac=1, random_state=0)
        merged = other.merge(ours, on="episode_id", suffixes=("", "_ours"))
        for metric in ("success", "soft_spl", "collisions"):
            diff = results[variant].diff[metric]
            assert diff.n == len(merged) == EPISODES
            assert diff.mean == pytest.approx((merged[metric] - merged[f"{metric}_ours"]).mean())


def test_paired_difference_known_case():
    ours = pd.DataFrame({"episode_id": ["a", "b", "c", "d"], "success": [1.0, 0.0, 1.0, 0.0]})
    # Shuffled, and with one episode Ours never played: it must be ignored.
    other = pd.DataFrame({"episode_id": ["d", "x", "c", "a", "b"], "success": [1.0, 0.0, 1.0, 1.0, 1.0]})
    diff = paired_difference(other, ours, "success", resamples=2000, seed=0)
    # a: 1-1, b: 1-0, c: 1-1, d: 1-0 -> 0.5 (unpaired means would give 0.8 - 0.5 = 0.3)
    assert diff.n == 4 and diff.mean == pytest.approx(0.5)
    assert diff.contains(diff.mean) and diff.low < 0.5 < diff.high


def test_mix_weight_lookup():
    assert find_mix_weight({"sim": {"x": 1}, "model": {"mix_weight": 0.3},
                            "a": {"b": {"mix_weight": 0.9}}}) == 0.3  # shallowest wins
    assert find_mix_weight({"model": {}}) is None
    assert mix_weight_of({"agent.mix_weight": "0.25", "agent.kind": "navllm"}) == 0.25
    assert mix_weight_of({"agent.model.mix_weight": "0.7"}) == 0.7
    assert mix_weight_of({"agent.kind": "il"}) is None


def test_bootstrap_interval_contains_mean(store):
    for res in store["report"].results.values():
        for est in [*res.est.values(), *res.diff.values(), *res.categories.values()]:
            assert est.n == 0 or est.contains(est.mean)
    rng = np.random.default_rng(1)
    x = rng.random(50)
    a, b = bootstrap_mean(x, 2000, seed=3), bootstrap_mean(x, 2000, seed=3)
    assert a == b and a.low < x.mean() < a.high  # seeded: the same interval every time
    wide, narrow = bootstrap_mean(x[:10], 2000, 3), bootstrap_mean(np.tile(x, 10), 2000, 3)
    assert (narrow.high - narrow.low) < (wide.high - wide.low)


def test_figures_non_empty(store):
    fig_dir = store["report"].dir / "figures"
    names = {p.name for p in fig_dir.glob("*.png")}
    assert names == {"mix_weight.png", "category_success.png", "trajectories_direct_action.png",
                     "trajectories_no_collision_check.png", "learning_curves.png"}
    for p in fig_dir.glob("*.png"):
        assert p.stat().st_size > 15_000, p
    md = store["report"].markdown.read_text()
    assert "![Success and SoftSPL against the mixing weight](figures/mix_weight.png)" in md
    assert "Figure skipped" not in md
    assert f"RL: 1,280 frames (run `{store['train_rl'][:8]}`)" in md  # each baseline's frames, in the text


def test_missing_run_skips_figure_with_command(store):
    ours = store["report"].selection.chosen["full"]
    with pytest.raises(figs.Skipped, match=r"python -m navllm.run \+variant=direct_action profile=tiny"):
        figs.trajectory_figure(ours, None, "direct_action", "outcome", store["tmp"], "tiny")


def test_report_run_logged(store):
    client, report = store["client"], store["report"]
    run = client.get_run(report.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["navllm.stage"] == "report"
    assert run.data.tags["navllm.report.full"] == report.selection.chosen["full"].run_id
    top = {a.path for a in client.list_artifacts(report.run_id)}
    assert {"report.md", "report.tex", "figures"} <= top
    assert len(client.list_artifacts(report.run_id, "figures")) == 5


def test_no_experiment_says_which_command(tmp_path):
    cfg = OmegaConf.create({"profile": {"name": "tiny"},
                            "tracking": {"uri": f"sqlite:///{tmp_path}/none.db", "experiment": "navllm-tiny"},
                            "report": {"dir": str(tmp_path / "r"), "bootstrap_resamples": 10,
                                       "bootstrap_seed": 0, "confidence": 0.95,
                                       "default_mix_weight": 0.5, "log_to_mlflow": False}})
    with pytest.raises(ReportError, match="python -m navllm"):
        build_report(cfg)
    mlflow.MlflowClient(tracking_uri=cfg.tracking.uri).create_experiment("navllm-small")
    with pytest.raises(ReportError, match=r"No MLflow experiment 'navllm-tiny'.*profile=tiny"):
        build_report(cfg)


def test_cli_builds_from_store(store, tmp_path):
    out = tmp_path / "cli_report"
    env = {**os.environ, "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}
    proc = subprocess.run(
        [sys.executable, "-m", "navllm.report", "profile=tiny", f"tracking.uri={store['uri']}",
         f"report.dir={out}", f"report.default_mix_weight={DEFAULT_WEIGHT}", "report.log_to_mlflow=false"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "report.md").exists() and (out / "report.tex").exists()
    assert len(list((out / "figures").glob("*.png"))) == 4
