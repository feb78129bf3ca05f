"""The report builder on a real MLflow store.

The store holds two kinds of eval runs:

- real ones, made by the pipeline's own code: `world_stage` fixes the tiny episodes and
  `eval_stage` evaluates a `RandomAgent` on them (real pybullet episodes, real `episodes.csv` /
  `trajectories.json` artifacts, real tags) as `full`, `direct_action` and `no_collision_check`;
- written ones, logged with MLflow's client: the same episode ids and homes with hand-made
  outcomes (several training seeds, the other evaluation mode, sweep trials on val, a debug run
  with fewer episodes, a run without the eval-identity tags), so that the right answers are known.

Each run carries the eval-identity tags (`navllm.eval.split/world/episodes/max_steps/mode`): the
eval stage writes them, and the written runs copy the real runs' test world key.
"""
from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import mlflow
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from navllm.config import load_config
from navllm.eval.agent import RandomAgent
from navllm.report import ReportError, build_report
from navllm.report import figures as figs
from navllm.report.findings import HOLDS, INCONCLUSIVE, NOT_RUN, REVERSED, verdict
from navllm.report.stats import (Estimate, HierarchicalBootstrap, bootstrap_mean, hierarchical_mean,
                                 paired_difference)
from navllm.report.store import Expected, expected_identity, find_mix_weight, mix_weight_of, select_runs
from navllm.tracking.types import RunContext

EPISODES = 6
MAX_STEPS = 40
DEFAULT_WEIGHT = 0.5
VAL_WORLD = "valworld0000"
IDENTITY = ("split", "world", "episodes", "max_steps", "mode")


def _log_run(client, experiment_id, tmp, variant, seed, table, *, split="test", world, mode,
             episodes=EPISODES, max_steps=MAX_STEPS, weight=None, parent=None, start=0, tagged=True,
             extra_tags=None):
    """An eval run written with MLflow's client: tags, params and an episodes.csv artifact."""
    tags = {"navllm.stage": "eval", "navllm.variant": variant, "navllm.profile": "tiny",
            "navllm.seed": str(seed), "navllm.cache_key": f"written-{variant}-{seed}-{start}",
            **(extra_tags or {})}
    if tagged:
        tags.update({f"navllm.eval.{k}": str(v) for k, v in zip(
            IDENTITY, (split, world, episodes, max_steps, mode))})
    if parent:
        tags["mlflow.parentRunId"] = parent
    run_id = client.create_run(experiment_id, start_time=1_000_000_000_000 + start, tags=tags).info.run_id
    if weight is not None:
        client.log_param(run_id, "agent.mix_weight", weight)
    path = tmp / f"written_{run_id}" / "episodes.csv"
    path.parent.mkdir(parents=True)
    table.to_csv(path, index=False)
    client.log_artifact(run_id, str(path))
    client.set_terminated(run_id, "FINISHED")
    return run_id


def _outcomes(template: pd.DataFrame, success, soft_spl=None, parse_failures=0, steps=20,
              followed=None) -> pd.DataFrame:
    table = template[["episode_id", "scene_seed", "goal_category"]].copy()
    table["success"] = np.asarray(success, dtype=float)
    table["soft_spl"] = table["success"] * 0.5 if soft_spl is None else soft_spl
    table["spl"] = table["success"] * 0.4
    table["collisions"] = 3
    table["distance_to_goal"] = 1.0 - table["success"]
    table["steps"] = steps
    table["parse_failures"] = parse_failures
    # as episodes.csv writes it: a count for agents with the collector's suggestion, else empty
    table["followed_suggestion"] = np.nan if followed is None else followed
    return table


def _settings(tmp, **extra):
    return [f"report.dir={tmp}/reports/tiny", *_identity_settings(), *[f"report.{k}={v}" for k, v in extra.items()]]


def _identity_settings():
    return [f"report.default_mix_weight={DEFAULT_WEIGHT}",
            f"report.identity.episodes={EPISODES}", f"report.identity.max_steps={MAX_STEPS}",
            f"report.identity.val_episodes={EPISODES}", f"report.identity.val_max_steps={MAX_STEPS}",
            "report.bootstrap_resamples=2000",
            "report.composed_runs_only=false"]  # the written runs' stage keys are made up


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from navllm import stages

    tmp = tmp_path_factory.mktemp("report_store")
    uri = f"sqlite:///{tmp}/mlflow.db"
    cfg = load_config([
        "+variant=full", "profile=tiny", f"tracking.uri={uri}", f"cache_dir={tmp}/cache",
        "eval.num_envs=1", f"eval.episodes={EPISODES}", f"eval.max_steps={MAX_STEPS}", *_settings(tmp),
    ])
    ctx = RunContext.from_config(cfg)
    world = stages.world_stage(ctx, "test")
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("navllm-tiny").experiment_id

    real = {}  # real RandomAgent evaluations (trajectories for the figures)
    for variant, seed in (("full", 4), ("direct_action", 6), ("no_collision_check", 7)):
        agent = {"kind": "random", "seed": seed, "variant": variant, "mix_weight": DEFAULT_WEIGHT,
                 "mode": "argmax"}
        if variant == "full":
            agent.update(llm="random-stand-in", trainable=["projections"])
        out = stages.eval_stage(dataclasses.replace(ctx, variant=variant), world, None,
                                lambda s=seed: RandomAgent(s), agent)
        tags = client.get_run(out.run_id).data.tags  # the eval stage's identity tags
        assert [tags[f"navllm.eval.{k}"] for k in IDENTITY] == ["test", world.key, str(EPISODES),
                                                               str(MAX_STEPS), "argmax"]
        real[variant] = out.run_id
    test_world = client.get_run(real["full"]).data.tags["navllm.eval.world"]
    template = _episodes(client, real["full"], tmp)
    ones, zeros = np.ones(EPISODES), np.zeros(EPISODES)
    alternating = np.arange(EPISODES) % 2

    def log(variant, seed, table, **kw):
        kw.setdefault("world", test_world)
        return _log_run(client, exp, tmp, variant, seed, table, **kw)

    written = {
        # IL, sampled: three training seeds; seed 1 twice (the later one counts)
        "il_0": log("il", 0, _outcomes(template, zeros), mode="sampled", start=10),
        "il_1_old": log("il", 1, _outcomes(template, ones), mode="sampled", start=11),
        "il_1": log("il", 1, _outcomes(template, alternating), mode="sampled", start=12),
        "il_2": log("il", 2, _outcomes(template, zeros), mode="sampled", start=13),
        # debug and legacy runs of IL: never a row
        "il_debug": log("il", 0, _outcomes(template.head(5), ones[:5]), mode="sampled", episodes=5, start=20),
        "il_val": log("il", 0, _outcomes(template, ones), mode="sampled", split="val", start=21),
        "il_legacy": log("il", 0, _outcomes(template, ones), mode="sampled", tagged=False, start=22),
        # the other mode of IL and of Ours
        "il_argmax": log("il", 0, _outcomes(template, ones, soft_spl=ones), mode="argmax", start=30),
        "full_sampled": log("full", 0, _outcomes(template, ones, soft_spl=ones, parse_failures=2, steps=20,
                                                      followed=5),
                            mode="sampled", weight=DEFAULT_WEIGHT, start=31),
        "rl": log("rl", 0, _outcomes(template, alternating), mode="sampled", start=32),
    }
    sweep = client.create_run(exp, tags={"navllm.stage": "sweep", "navllm.variant": "full",
                                         "navllm.sweep": "mixing_weight-tiny"}).info.run_id
    sweep_success = {0.0: zeros, 0.2: alternating, DEFAULT_WEIGHT: ones, 0.8: zeros, 1.0: alternating}
    for i, (w, success) in enumerate(sweep_success.items()):
        written[f"trial_{w:g}"] = log("full", 0, _outcomes(template, success), mode="argmax", split="val",
                                      world=VAL_WORLD, weight=w, parent=sweep, start=40 + i)
    written["trial_debug"] = log("full", 0, _outcomes(template, ones), mode="argmax", split="val",
                                 world=VAL_WORLD, weight=0.3, parent=sweep, episodes=2, start=50)
    client.set_terminated(sweep, "FINISHED")

    # RL's training curve, logged as PPOTrainer logs it (per update: train/frames, train/success,
    # train/episode_return), on a train_rl run the rl eval run names as its upstream
    train_rl = client.create_run(client.get_experiment_by_name("navllm-tiny").experiment_id,
                                 tags={"navllm.stage": "train_rl", "navllm.variant": "rl"}).info.run_id
    for update in range(5):
        for key, value in (("frames", 256 * (update + 1)), ("success", 0.05 * update), ("episode_return", update - 5.0)):
            client.log_metric(train_rl, f"train/{key}", value, step=update)
    client.set_terminated(train_rl, "FINISHED")
    client.set_tag(written["rl"], "navllm.upstream.train_rl", train_rl)

    report = build_report(cfg)
    return {"cfg": cfg, "uri": uri, "tmp": tmp, "real": real, "written": written, "report": report,
            "client": client, "test_world": test_world, "template": template, "exp": exp,
            "train_rl": train_rl}


def _episodes(client, run_id, tmp) -> pd.DataFrame:
    path = client.download_artifacts(run_id, "episodes.csv", str(tmp / f"check_{run_id}"))
    table = pd.read_csv(path)
    table["episode_id"] = table["episode_id"].astype(str)
    return table


# --- selection ------------------------------------------------------------------------------


def test_selection_by_identity(store):
    rows, w = store["report"].selection.rows, store["written"]
    assert [r.run_id for r in rows["il"]] == [w["il_0"], w["il_1"], w["il_2"]]  # debug/val/legacy out
    assert [r.run_id for r in rows["il_argmax"]] == [w["il_argmax"]]
    assert [r.run_id for r in rows["full"]] == [store["real"]["full"]]  # not the sampled one, no trial
    assert [r.run_id for r in rows["full_sampled"]] == [w["full_sampled"]]
    for missing in ("semexp", "rl_ft", "no_ft", "consecutive_obs"):
        assert rows[missing] == []
    sel = store["report"].selection
    # the header's count: every eval run of the profile (rows, debug, legacy, sweep trials)
    assert sel.all_eval_runs == len(store["real"]) + len(store["written"])
    assert f"({sel.all_eval_runs} eval runs; " in store["report"].markdown.read_text()
    assert sel.world_key == store["test_world"]
    assert [p.weight for p in sel.sweep_points] == [0.0, 0.2, DEFAULT_WEIGHT, 0.8, 1.0]  # not 0.3
    assert sel.chosen_weight == DEFAULT_WEIGHT and sel.chosen_test == rows["full"]
    notes = " ".join(sel.notes)
    assert "no eval-identity tags" in notes and w["il_legacy"][:8] in notes
    assert "another eval identity" in notes and ("episodes=5" in notes or "split=val" in notes)


def test_debug_run_never_a_row(store):
    md = store["report"].markdown.read_text()
    w = store["written"]
    for debug in ("il_debug", "il_val", "il_legacy", "il_1_old", "trial_debug"):
        assert f"`{w[debug]}`" not in md  # not in any row's provenance
    assert f"`{w['il_1']}`" in md


@pytest.fixture(scope="module")
def written_db(tmp_path_factory):
    """One sqlite store for the small written-runs tests (each its own experiment): making a
    store runs MLflow's migrations, seconds each."""
    return f"sqlite:///{tmp_path_factory.mktemp('written')}/mlflow.db"


def _written_store(uri, tmp_path, name, runs):
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment(name)
    template = pd.DataFrame({"episode_id": [f"val_{i}" for i in range(4)], "scene_seed": [1, 1, 2, 2],
                             "goal_category": ["bed"] * 4})
    ids = [_log_run(client, exp, tmp_path, v, seed, _outcomes(template, np.ones(4)), episodes=4,
                    world=world, mode=mode, start=i) for i, (v, seed, world, mode) in enumerate(runs)]
    return ids


EXPECT4 = Expected(4, MAX_STEPS, 4, MAX_STEPS, "test")


def test_mixed_world_keys_of_one_method_name_the_runs(written_db, tmp_path):
    uri, name = written_db, "one-method"
    ids = _written_store(uri, tmp_path, name, [("il", 0, "worldA", "sampled"), ("il", 1, "worldB", "sampled")])
    with pytest.raises(ReportError) as err:
        select_runs(uri, name, "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s")
    text = str(err.value)
    assert ids[0] in text and ids[1] in text and "worldA" in text and "worldB" in text
    assert "(il)" in text and "report.world=" in text and "mlflow runs delete" in text
    # Pinning the world picks one.
    sel = select_runs(uri, name, "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s", world="worldB")
    assert [r.run_id for r in sel.rows["il"]] == [ids[1]]


def test_methods_on_different_worlds_name_the_runs(written_db, tmp_path):
    uri, name = written_db, "two-methods"
    ids = _written_store(uri, tmp_path, name, [("il", 0, "worldA", "sampled"), ("rl", 0, "worldB", "sampled")])
    with pytest.raises(ReportError, match=r"2 different worlds") as err:
        select_runs(uri, name, "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s")
    assert f"{ids[0]} (il)" in str(err.value) and f"{ids[1]} (rl)" in str(err.value)


def test_rows_from_two_kinds_of_machine_are_noted(written_db, tmp_path):
    """Trained stages differ in their last bits between CPU instruction sets, so a report whose
    rows ran on two kinds of machine says so; one kind (or runs without the tags) says nothing."""
    client = MlflowClient(tracking_uri=written_db)
    template = pd.DataFrame({"episode_id": [f"val_{i}" for i in range(4)], "scene_seed": [1, 1, 2, 2],
                             "goal_category": ["bed"] * 4})
    machines = {"a": ("EPYC", "AVX512"), "b": ("Xeon", "AVX2")}
    for name, kinds in (("two-machines", "ab"), ("one-machine", "aa")):
        exp = client.create_experiment(name)
        for i, (variant, kind) in enumerate(zip(("il", "rl"), kinds)):
            cpu, isa = machines[kind]
            _log_run(client, exp, tmp_path, variant, 0, _outcomes(template, np.ones(4)), episodes=4,
                     world="worldA", mode="sampled", start=i,
                     extra_tags={"navllm.machine.cpu": cpu, "navllm.machine.isa": isa})
    notes = select_runs(written_db, "two-machines", "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s").notes
    assert any("2 kinds of machine" in n and "EPYC (AVX512)" in n and "Xeon (AVX2)" in n for n in notes), notes
    notes = select_runs(written_db, "one-machine", "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s").notes
    assert not any("kinds of machine" in n for n in notes), notes


@pytest.mark.parametrize("success_at, verdict_expected", [
    ({0.2: [0, 0, 0, 0], 0.8: [1, 1, 1, 1]}, HOLDS),  # 0.8 is the best weight, clear of the next
    ({0.2: [1, 1, 1, 0], 0.8: [1, 1, 1, 1], 1.0: [0, 0, 0, 0]}, INCONCLUSIVE),  # 0.8 best by one episode
    ({0.2: [1, 1, 1, 1], 0.8: [1, 1, 1, 1]}, INCONCLUSIVE),  # tied with 0.2: not a win
    ({0.5: [1, 1, 1, 1], 0.8: [1, 1, 1, 0]}, INCONCLUSIVE),  # 0.5 best, within noise of 0.8
    ({0.5: [1, 1, 1, 1], 0.8: [0, 0, 0, 0]}, REVERSED),
])
def test_sweep_claim(written_db, tmp_path, success_at, verdict_expected):
    from navllm.report.findings import sweep_finding

    client = MlflowClient(tracking_uri=written_db)
    name = f"sweep-{tmp_path.name}"  # one experiment per case
    exp = client.create_experiment(name)
    parent = client.create_run(exp, tags={"navllm.stage": "sweep", "navllm.sweep": "mixing_weight-tiny"}).info.run_id
    template = pd.DataFrame({"episode_id": [f"val_{i}" for i in range(4)], "scene_seed": [1, 1, 2, 2],
                             "goal_category": ["bed"] * 4})
    for i, (w, success) in enumerate(success_at.items()):
        _log_run(client, exp, tmp_path, "full", 0, _outcomes(template, success), split="val", world=VAL_WORLD,
                 mode="argmax", episodes=4, weight=w, parent=parent, start=i)
    # a fine-tuning sweep's trial is `full` on val too, at a weight of its own: no mixing-weight point
    budget = client.create_run(exp, tags={"navllm.stage": "sweep", "navllm.sweep": "finetune_budget-tiny"}).info.run_id
    _log_run(client, exp, tmp_path, "full", 0, _outcomes(template, [1, 1, 1, 1]), split="val", world=VAL_WORLD,
             mode="argmax", episodes=4, weight=0.1, parent=budget, start=9)
    sel = select_runs(written_db, name, "tiny", EXPECT4, DEFAULT_WEIGHT, tmp_path / "s")
    assert sorted(p.weight for p in sel.sweep_points) == sorted(success_at)
    found = sweep_finding(sel, HierarchicalBootstrap(2000, 0), "tiny")
    assert found.verdict == verdict_expected, found
    # the chosen weight: the best val success; of tied weights the default (0.5: none here), else
    # the lowest
    best = max(success_at, key=lambda w: (np.mean(success_at[w]), -w))
    assert sel.chosen_weight == best and f"best w = {best:g}" in found.note
    assert found.delta is not None  # every verdict comes with its paired difference
    if best == 0.8:
        assert "next-best w (0.2)" in found.claim


def test_store_without_identity_tags_builds_with_not_run_rows(written_db, tmp_path):
    """A store logged before the eval-identity tags: no row, every claim `not run`, no crash."""
    uri = written_db
    client = MlflowClient(tracking_uri=uri)
    exp = client.create_experiment("legacy")
    template = pd.DataFrame({"episode_id": ["a", "b"], "scene_seed": [1, 2], "goal_category": ["bed"] * 2})
    legacy = _log_run(client, exp, tmp_path, "il", 0, _outcomes(template, np.ones(2)), world="w",
                      mode="sampled", tagged=False)
    cfg = OmegaConf.create({"profile": {"name": "tiny"},
                            "tracking": {"uri": uri, "experiment": "legacy"},
                            "report": {"dir": str(tmp_path / "r"), "bootstrap_resamples": 100,
                                       "bootstrap_seed": 0, "confidence": 0.95,
                                       "default_mix_weight": DEFAULT_WEIGHT, "log_to_mlflow": False,
                                       "identity": {"episodes": 2, "max_steps": MAX_STEPS,
                                                    "val_episodes": 2, "val_max_steps": MAX_STEPS}}})
    report = build_report(cfg)
    assert not any(r.ran for r in report.results.values())
    assert {f.verdict for f in report.findings} == {NOT_RUN}
    md = report.markdown.read_text()
    assert "no eval-identity tags" in md and legacy[:8] in md
    assert "not run: `python -m navllm.run +variant=il profile=tiny`" in md


def test_expected_identity_is_the_profiles_composed_default():
    got = expected_identity(OmegaConf.create({"identity": {"episodes": None, "max_steps": None,
                                                           "val_episodes": None, "val_max_steps": None}}),
                            "tiny")
    for split, episodes, max_steps in (("test", got.episodes, got.max_steps),
                                       ("val", got.val_episodes, got.val_max_steps)):
        cfg = load_config(["+variant=full", "profile=tiny", f"eval.split={split}"])
        assert (episodes, max_steps) == (int(cfg.eval.episodes), int(cfg.eval.max_steps))
    pinned = expected_identity(OmegaConf.create({"identity": {"episodes": 5, "max_steps": 7,
                                                              "val_episodes": 3, "val_max_steps": 9}}), "tiny")
    assert (pinned.episodes, pinned.max_steps, pinned.val_episodes, pinned.val_max_steps) == (5, 7, 3, 9)


# --- numbers -------------------------------------------------------------------------------


def test_seeds_aggregated(store):
    res = store["report"].results["il"]
    client, tmp, w = store["client"], store["tmp"], store["written"]
    per_seed = [_episodes(client, w[k], tmp)["success"].mean() for k in ("il_0", "il_1", "il_2")]
    assert res.seeds == ["0", "1", "2"] and res.est["success"].seeds == 3
    assert res.est["success"].mean == pytest.approx(np.mean(per_seed))  # 0, 0.5, 0 -> 1/6
    md = store["report"].markdown.read_text()
    spread = md.split("### Between-seed spread")[1]
    il_line = next(line for line in spread.splitlines() if line.startswith("| IL |"))
    assert "0.000, 0.500, 0.000" in il_line and "0.000–0.500" in il_line


def test_numbers_come_from_the_runs(store):
    client, tmp = store["client"], store["tmp"]
    for variant in ("full", "direct_action"):
        res = store["report"].results[variant]
        table = _episodes(client, res.run.run_id, tmp)
        assert len(table) == EPISODES == res.episodes
        assert res.est["success"].mean == pytest.approx(table["success"].mean())
        assert res.est["collisions"].mean == pytest.approx(table["collisions"].mean())
        logged = client.get_run(res.run.run_id).data.metrics
        assert res.est["soft_spl"].mean == pytest.approx(logged["soft_spl"])
        assert res.est["parse_failure_rate"].mean == pytest.approx(logged["parse_failure_rate"])


def test_paired_differences_on_matched_episodes(store):
    client, tmp = store["client"], store["tmp"]
    results = store["report"].results
    ours = _episodes(client, results["full"].run.run_id, tmp)
    for variant in ("direct_action", "no_collision_check", "il_argmax"):
        other = _episodes(client, results[variant].run.run_id, tmp).sample(frac=1, random_state=0)
        merged = other.merge(ours, on="episode_id", suffixes=("", "_ours"))
        for metric in ("success", "soft_spl", "collisions"):
            diff = results[variant].diff[metric]
            assert diff.n == len(merged) == EPISODES
            assert diff.mean == pytest.approx((merged[metric] - merged[f"{metric}_ours"]).mean())


def test_mode_parse_failure_and_follow_rate_columns(store):
    md = store["report"].markdown.read_text()
    table1 = md.split("### Table 1")[1].split("###")[0]
    header = table1.splitlines()[2]
    assert "| Mode |" in header and "Parse-failure rate" in header
    cells = {line.split(" | ")[0]: line.split(" | ") for line in table1.splitlines() if line.startswith("| ")}
    assert cells["| IL (`il`)"][1] == "sampled" and cells["| Ours (`full`)"][1] == "argmax"
    assert cells["| IL (`il`)"][8] == "n/a"  # not a NavLLM row
    assert cells["| Ours (`full`)"][8].startswith("0.0000")  # RandomAgent never fails to parse
    modes = md.split("### Evaluation mode")[1].split("###")[0]
    sampled = next(line for line in modes.splitlines() if line.startswith("| Ours (sampled)"))
    assert " | sampled | " in sampled and "0.1000 [0.1000, 0.1000]" in sampled  # 2 failures / 20 steps
    assert "0.250 [0.250, 0.250]" in sampled  # 5 of 20 steps took the collector's suggestion
    assert "| Follow rate |" in header
    assert cells["| IL (`il`)"][9] == "n/a"  # an empty followed_suggestion column: no rate
    assert any(line.startswith("| IL (argmax) (`il`) | argmax |") for line in modes.splitlines())
    table3 = md.split("### Table 3")[1].split("###")[0]
    assert "| Mode | argmax | argmax |" in table3 and "Parse-failure rate" in table3
    tex = store["report"].latex.read_text()
    assert "Methods & Mode &" in tex and "Parse fail. & Follow" in tex and "IL (argmax)" in tex


# --- the hierarchical bootstrap ------------------------------------------------------------


def _homes_table(values, homes):
    return pd.DataFrame({"episode_id": [f"e{i:03d}" for i in range(len(values))], "scene_seed": homes,
                         "success": np.asarray(values, dtype=float)})


def test_home_clustering_widens_the_interval():
    """One home's episodes all succeed, the other four's all fail: the episodes are not
    independent draws, and the interval must say so."""
    values = [1.0] * 10 + [0.0] * 40
    homes = [i // 10 for i in range(50)]
    hier = hierarchical_mean(_homes_table(values, homes), "success", 4000, seed=0)
    naive = bootstrap_mean(values, 4000, seed=0)
    assert hier.mean == naive.mean == pytest.approx(0.2) and hier.homes == 5
    assert (hier.high - hier.low) > 2 * (naive.high - naive.low)
    # Without home structure (every episode its own home) it is the naive bootstrap's width.
    flat = hierarchical_mean(_homes_table(values, list(range(50))), "success", 4000, seed=0)
    assert abs((flat.high - flat.low) - (naive.high - naive.low)) < 0.05


def test_bootstrap_is_seeded_and_resamples_episodes_within_homes():
    rng = np.random.default_rng(1)
    table = _homes_table(rng.random(40), [i // 8 for i in range(40)])
    a = hierarchical_mean(table, "success", 2000, seed=3)
    assert a == hierarchical_mean(table, "success", 2000, seed=3) and a.contains(a.mean)
    assert a.low < a.mean < a.high
    # One home: the interval comes from the episodes within it alone (still not zero width).
    one = hierarchical_mean(_homes_table(rng.random(20), [7] * 20), "success", 2000, seed=0)
    assert one.homes == 1 and one.high - one.low > 0.05
    # Constant outcomes: a zero-width interval.
    const = hierarchical_mean(_homes_table(np.ones(12), [i // 3 for i in range(12)]), "success", 500)
    assert const.low == const.high == const.mean == 1.0


def test_seeds_resampled():
    homes = [i // 5 for i in range(20)]
    same = [_homes_table(np.full(20, 0.5), homes) for _ in range(3)]
    spread = [_homes_table(np.full(20, v), homes) for v in (0.0, 0.5, 1.0)]
    boot = HierarchicalBootstrap(4000, 0)
    assert boot.estimate(same, "success").high - boot.estimate(same, "success").low == 0
    est = boot.estimate(spread, "success")
    assert est.mean == pytest.approx(0.5) and est.seeds == 3
    assert est.low < 0.3 and est.high > 0.7  # only the seeds vary: the interval comes from them


def test_paired_difference_properties():
    rng = np.random.default_rng(0)
    homes = [i // 6 for i in range(30)]
    a = _homes_table(rng.random(30) < 0.5, homes)
    # Identical methods: exactly 0, zero width (same draws for both).
    same = paired_difference(a, a.sample(frac=1, random_state=1), "success", 2000, seed=0)
    assert same.mean == same.low == same.high == 0.0 and same.n == 30
    # Shuffled, with an episode only one played (ignored): pairs on episode_id.
    ours = pd.DataFrame({"episode_id": ["a", "b", "c", "d"], "scene_seed": [1, 1, 2, 2],
                         "success": [1.0, 0.0, 1.0, 0.0]})
    other = pd.DataFrame({"episode_id": ["d", "x", "c", "a", "b"], "scene_seed": [2, 3, 2, 1, 1],
                          "success": [1.0, 0.0, 1.0, 1.0, 1.0]})
    diff = paired_difference(other, ours, "success", 2000, seed=0)
    assert diff.n == 4 and diff.mean == pytest.approx(0.5)  # unpaired: 0.8 - 0.5 = 0.3
    assert diff.contains(0.5) and diff.low <= 0.5 <= diff.high
    # A constant shift is known exactly: the paired interval has zero width.
    b = a.assign(success=a["success"] + 0.25)
    shift = paired_difference(b, a, "success", 2000, seed=0)
    assert shift.low == pytest.approx(0.25) and shift.high == pytest.approx(0.25)


def test_ratio_metric():
    table = pd.DataFrame({"episode_id": ["a", "b", "c"], "scene_seed": [1, 2, 3],
                          "parse_failures": [1, 0, 3], "steps": [10, 10, 20]})
    est = HierarchicalBootstrap(1000, 0).estimate([table], "parse_failures", denominator="steps")
    assert est.mean == pytest.approx(4 / 40) and est.low <= 0.1 <= est.high


def test_verdict_rule():
    assert verdict(Estimate(0.2, 0.1, 0.3, 10)) == HOLDS
    assert verdict(Estimate(-0.2, -0.3, -0.1, 10)) == REVERSED
    assert verdict(Estimate(0.1, -0.1, 0.3, 10)) == INCONCLUSIVE
    assert verdict(Estimate(-2.0, -3.0, -1.0, 10), lower_is_better=True) == HOLDS  # fewer collisions
    assert verdict(Estimate(2.0, 1.0, 3.0, 10), lower_is_better=True) == REVERSED


# --- the report -------------------------------------------------------------------------------


def _finding(report, source, metric_label):
    return next(f for f in report.findings if f.source == source and metric_label in f.claim)


def test_findings_open_report_md(store):
    report = store["report"]
    md = report.markdown.read_text()
    sections = [line for line in md.splitlines() if line.startswith("## ")]
    assert sections[0] == "## Findings: the paper's claims"
    assert md.index("## Findings") < md.index("### Table 1")
    # Known answers from the written runs:
    assert _finding(report, "Ours vs IL, both sampled", "Success").verdict == HOLDS  # 1 vs 1/6
    assert _finding(report, "Ours vs IL, both argmax", "SoftSPL").verdict in (REVERSED, INCONCLUSIVE)
    semexp = [f for f in report.findings if "SemExp" in f.claim]
    assert semexp and all(f.verdict == NOT_RUN and "+variant=semexp" in f.note for f in semexp)
    sweep = _finding(report, "Mixing-weight sweep", "")
    assert sweep.verdict == REVERSED  # w=0.5 succeeds everywhere, 0.8 nowhere (val)
    assert sweep.delta.mean == pytest.approx(1.0) and "best w = 0.5" in sweep.note
    for f in report.findings:  # each verdict follows from its interval
        if f.delta is not None and f.source != "Mixing-weight sweep":
            assert f.verdict == verdict(f.delta, "Collisions" in f.claim)
        line = next(line for line in md.splitlines() if f.claim in line and f.source in line)
        assert f"**{f.verdict}**" in line and f.paper in line
    assert len(report.findings) == 8 + 6 + 4 + 6 + 1  # Table 3: collisions per episode and per step
    ours_il = next(line for line in md.splitlines() if "Ours vs IL, both sampled" in line and "Success" in line)
    assert "IL 0.5980" in ours_il and "Ours 0.6790" in ours_il  # the paper's numbers beside ours


def test_findings_open_report_tex(store):
    tex = store["report"].latex.read_text()
    assert tex.index(r"\section*{Findings: the paper's claims}") < tex.index("tbl:sota_bc")
    assert r"\usepackage{booktabs,graphicx,amsmath,longtable}" in tex and r"\begin{longtable}" in tex
    for v in (r"\textbf{holds}", r"\textbf{reversed}", r"\textbf{not run}"):
        assert v in tex


def test_three_tables_with_numbers_and_not_run(store):
    md = store["report"].markdown.read_text()
    for title in ("### Table 1", "### Table 2", "### Table 3", "### Success by goal category"):
        assert title in md
    il_row = next(line for line in md.splitlines() if line.startswith("| IL (`il`)"))
    assert "0.5980" in il_row and "0.3051" in il_row  # the paper's, labelled as such
    est = store["report"].results["il"].est["success"]
    assert f"{est.mean:.3f} [{est.low:.3f}, {est.high:.3f}]" in il_row
    semexp_row = next(line for line in md.splitlines() if line.startswith("| SemExp"))
    assert "not run: `python -m navllm.run +variant=semexp profile=tiny`" in semexp_row
    table3 = md.split("### Table 3")[1].split("###")[0]
    assert "Collision count" in table3 and "39.7755" in table3 and "27.7615" in table3
    for runs in store["report"].selection.rows.values():  # every run traceable from the appendix
        for run in runs:
            assert run.run_id in md and run.tags["navllm.cache_key"] in md
    assert "`agent.llm` = `random-stand-in`" in md  # the backbone section reads the params
    assert "hierarchical bootstrap" in md and "homes (`scene_seed`)" in md
    tex = store["report"].latex.read_text()
    for token in (r"\toprule", r"\midrule", r"\bottomrule", "not run", "tbl:sota_bc",
                  "tbl:variants", "tbl:collision", "tbl:modes"):
        assert token in tex


def test_every_markdown_table_row_has_its_headers_cells(store):
    """A not-run row once carried one cell too many, shifting every column after it."""
    md = store["report"].markdown.read_text()
    tables = re.findall(r"(?m)^(\|.*\|\n\|(?:---\|)+\n(?:\|.*\|\n?)*)", md)
    assert len(tables) >= 5
    for table in tables:
        header, _rule, *rows = table.strip().splitlines()
        width = len(header.split(" | "))
        for row in rows:
            # split on the cell separator outside inline code (commands hold no " | ")
            assert len(row.split(" | ")) == width, f"{row!r} under {header!r}"


def test_mix_weight_lookup():
    assert find_mix_weight({"sim": {"x": 1}, "model": {"mix_weight": 0.3},
                            "a": {"b": {"mix_weight": 0.9}}}) == 0.3  # shallowest wins
    assert find_mix_weight({"model": {}}) is None
    assert mix_weight_of({"agent.mix_weight": "0.25", "agent.kind": "navllm"}) == 0.25
    assert mix_weight_of({"agent.model.mix_weight": "0.7"}) == 0.7
    assert mix_weight_of({"agent.kind": "il"}) is None


def test_intervals_contain_means(store):
    for res in store["report"].results.values():
        for est in [*res.est.values(), *res.diff.values(), *res.categories.values()]:
            assert est.n == 0 or est.contains(est.mean)


def test_figures_non_empty(store):
    fig_dir = store["report"].dir / "figures"
    names = {p.name for p in fig_dir.glob("*.png")}
    assert {"mix_weight.png", "category_success.png", "trajectories_direct_action.png",
            "trajectories_no_collision_check.png", "learning_curves.png"} <= names
    for p in fig_dir.glob("*.png"):
        assert p.stat().st_size > 15_000, p
    md = store["report"].markdown.read_text()
    assert "![Success and SoftSPL against the mixing weight](figures/mix_weight.png)" in md
    caption = md.split("figures/mix_weight.png)")[1].split("\n\n")[1]
    assert "5 weights from the val sweep trials" in caption and "paper's 0.8" in caption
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
    assert len(client.list_artifacts(report.run_id, "figures")) >= 5


def test_no_experiment_says_which_command(tmp_path):
    cfg = OmegaConf.create({"profile": {"name": "tiny"},
                            "tracking": {"uri": f"sqlite:///{tmp_path}/none.db", "experiment": "navllm-tiny"},
                            "report": {"dir": str(tmp_path / "r"), "bootstrap_resamples": 10,
                                       "bootstrap_seed": 0, "confidence": 0.95,
                                       "default_mix_weight": 0.5, "log_to_mlflow": False,
                                       "identity": {"episodes": 2, "max_steps": 5,
                                                    "val_episodes": 2, "val_max_steps": 5}}})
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
         *_identity_settings(), f"report.dir={out}", "report.log_to_mlflow=false"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "report.md").exists() and (out / "report.tex").exists()
    assert (out / "report.md").read_text().splitlines()[2] == "## Findings: the paper's claims"


# --- where the time goes ----------------------------------------------------------------------


def test_stage_times_sum_each_stages_computed_runs(tmp_path):
    from navllm.report.timing import markdown_stage_times, stage_times

    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.create_experiment("navllm-tiny")
    t0 = 1_700_000_000_000
    minute = 60_000

    def run(stage, variant, start_min, minutes, status="FINISHED", **tags):
        run_id = client.create_run(exp, start_time=t0 + start_min * minute, tags={
            "navllm.stage": stage, "navllm.variant": variant, "navllm.profile": "tiny", **tags}).info.run_id
        client.set_terminated(run_id, status, end_time=t0 + (start_min + minutes) * minute)

    run("train_il", "il", 0, 30)
    run("eval", "il", 30, 2)
    run("eval", "full", 31, 4)
    run("eval", "full", 40, 1, **{"mlflow.parentRunId": "sweep"})
    run("sweep", "full", 39.5, 2)  # the trials' parent: its minutes are theirs, not counted twice
    run("finetune", "full", 32, 10, status="FAILED")  # an interrupted stage is no cost of a result
    run("report", "none", 45, 0.5)
    run("eval", "il", 50, 3, **{"navllm.profile": "small"})  # another profile's run

    times = stage_times(client, exp, profile="tiny")
    table = times.table.set_index("stage")
    assert list(table.index) == ["train_il", "eval", "eval (sweep trial)"]
    assert table.loc["eval", "runs"] == 2 and table.loc["eval", "minutes"] == pytest.approx(6.0)
    assert table.loc["eval", "longest_variant"] == "full"
    assert table["share"].sum() == pytest.approx(1.0)
    assert times.span_min == pytest.approx(41.0) and times.runs == 4
    assert times.busy_min == pytest.approx(36.0)  # 0-35 and 40-41: the gap 35-40 left out
    md = markdown_stage_times(times)
    assert "| train_il | 1 | 30.0 | 81% | 30.0 (il) |" in md
    assert "41.0 min, of which 36.0 with some stage computing" in md


def test_report_says_where_the_time_goes(store):
    md = store["report"].markdown.read_text()
    section = md.split("## Where the time goes", 1)[1]
    assert "| world_test | 1 |" in section and "| eval |" in section
