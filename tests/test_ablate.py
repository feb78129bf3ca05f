"""The ablation runner: jobs as parallel `navllm.run` processes sharing stages through the
cache, a failing job reported with its log and the others finished, a rerun computing nothing."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from tqdm import tqdm
from mlflow.tracking import MlflowClient

from navllm import ablate

FAST = ["eval.episodes=2", "sim.max_steps=40", "ablate.report=false", "semexp.goal_policy=frontier",
        "sim.splits.train.scenes=2", "sim.splits.train.episodes=4", "training.segmenter.episodes=2",
        "training.segmenter.steps=4", "training.segmenter.val_views=1", "training.ppo.updates=1"]


def _overrides(tmp, jobs_order, jobs=2):
    return ["profile=tiny", f"cache_dir={tmp}/cache", f"tracking.uri=sqlite:///{tmp}/mlflow.db",
            f"ablate.log_dir={tmp}/logs", f"ablate.jobs={jobs}", f"ablate.jobs_order=[{','.join(jobs_order)}]",
            *FAST]


def _eval_runs(tmp):
    client = MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    exp = client.get_experiment_by_name("navllm-tiny")
    return client.search_runs([exp.experiment_id], "tags.`navllm.stage` = 'eval'")


@pytest.mark.slow
def test_parallel_jobs_share_stages_and_a_failing_job_does_not_stop_the_rest(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the jobs' Hydra output dirs land here
    # semexp and rl both need the train world stage: two processes at once, one computes it. rl fails
    # while it runs (its train_rl cache directory is taken by a file), after the checks passed
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "train_rl").write_text("in the way")
    code = ablate.main(_overrides(tmp_path, ["semexp", "rl"]))
    assert code == 1
    out = capsys.readouterr().out
    assert "rl: FAILED" in out and "semexp: done" in out
    assert "train_rl" in (tmp_path / "logs" / "rl.log").read_text()
    logs = [(tmp_path / "logs" / f"{job}.log").read_text() for job in ("semexp", "rl")]
    assert sum(log.count("stage world_train  computing") for log in logs) == 1
    assert sum(log.count("stage world_train  reused") for log in logs) == 1
    assert [r.data.tags["navllm.variant"] for r in _eval_runs(tmp_path)] == ["semexp"]
    clock = json.loads((tmp_path / "logs" / "wall_clock.json").read_text())
    assert clock["done"] is False and len(clock["pieces"]) == 1  # a failed job: its rerun goes on counting

    # an unknown job fails the ablation before any job starts, in one line
    with pytest.raises(SystemExit) as stopped:
        ablate.main(_overrides(tmp_path, ["semexp", "no_such_variant"]))
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "job no_such_variant" in err and "Fix:" in err
    assert not (tmp_path / "logs" / "no_such_variant.log").exists()

    # with the way cleared rl runs (semexp, all cached, launches no process); once finished, a
    # rerun (one job at a time) computes nothing and starts no job process
    (tmp_path / "cache" / "train_rl").unlink()
    assert ablate.main(_overrides(tmp_path, ["semexp", "rl"], jobs=1)) == 0
    out = capsys.readouterr().out
    assert "semexp: nothing to run, every stage cached" in out and "rl: done" in out
    clock = json.loads((tmp_path / "logs" / "wall_clock.json").read_text())
    assert clock["done"] is True and len(clock["pieces"]) == 2
    assert ablate.main(_overrides(tmp_path, ["semexp", "rl"], jobs=1)) == 0
    out = capsys.readouterr().out
    for job in ("semexp", "rl"):
        assert f"{job}: nothing to run, every stage cached" in out and f"{job}: done" not in out
        log = (tmp_path / "logs" / f"{job}.log").read_text()
        assert "computing" in log  # the earlier attempts' logs are kept
        log = ablate.last_attempt(log)
        assert "computing" not in log and "stage eval         reused" in log
    assert len(_eval_runs(tmp_path)) == 2
    assert len(json.loads((tmp_path / "logs" / "wall_clock.json").read_text())["pieces"]) == 1  # a new ablation
    # ablate.reuse_check=false launches every job all the same
    assert ablate.main([*_overrides(tmp_path, ["semexp"], jobs=1), "ablate.reuse_check=false"]) == 0
    assert "semexp: done" in capsys.readouterr().out


def test_the_wall_clock_adds_up_an_ablations_pieces_and_leaves_out_the_gaps(tmp_path):
    path = tmp_path / "wall_clock.json"
    t0 = time.time() - 3 * 3600  # two earlier pieces, 60 and 15 min, with a 20-min gap between them
    pieces = [{"start": t0, "end": t0 + 3600}, {"start": t0 + 4800, "end": t0 + 5700}]
    path.write_text(json.dumps({"done": False, "pieces": pieces}))
    clock = ablate.WallClock(path)
    assert clock.minutes() == pytest.approx(75.0, abs=0.1)
    assert clock.describe().startswith("75.0 min over 3 pieces (60.0 + 15.0 + 0.0)")
    clock.beat(done=True)
    assert json.loads(path.read_text())["done"] is True
    assert ablate.WallClock(path).describe() == "0.0 min"  # done: the next invocation starts anew
    path.write_text("{not json")  # an unreadable record is started anew, not an error
    assert len(ablate.WallClock(path).pieces) == 1


def _sigint_as_at_a_terminal() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a shell's background job (CI's, nohup's) inherits it ignored


@pytest.mark.slow
def test_ctrl_c_stops_the_ablation_and_starts_no_further_job(tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) while the first of three jobs
    trains: exit 130 soon after, the job stopped, the two queued jobs never started, and the console
    says how to resume."""
    command = [sys.executable, "-m", "navllm.ablate", *_overrides(tmp_path, ["il", "rl", "semexp"], jobs=1)]
    ablation = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                start_new_session=True, preexec_fn=_sigint_as_at_a_terminal)
    first = tmp_path / "logs" / "il.log"  # run_job starts each attempt with "$ " and its command
    deadline = time.time() + 180
    while not (first.exists() and ablate.last_attempt(first.read_text()).startswith("$ ") and
               "stage train_il     computing" in first.read_text()):
        assert ablation.poll() is None, ablation.communicate()[0]
        assert time.time() < deadline, "the first job did not reach train_il within 3 minutes"
        time.sleep(0.2)
    os.killpg(ablation.pid, signal.SIGINT)
    out, _ = ablation.communicate(timeout=120)
    assert ablation.returncode == 130, out
    assert "interrupted: 2 job(s) not started (rl, semexp)" in out and "Run the same command again to resume" in out
    assert "KeyboardInterrupt" in first.read_text() and "stage train_il     done" not in first.read_text()
    for job in ("rl", "semexp"):  # their logs hold the ablation's reuse check only, not a job's run
        assert not ablate.last_attempt((tmp_path / "logs" / f"{job}.log").read_text()).startswith("$ ")


def test_jobs_repeat_per_seed_and_the_sweep_tunes_once():
    from navllm.config import load_config

    cfg = load_config(["profile=tiny", "ablate.seeds=[0,1]",
                       "ablate.jobs_order=[il,'il eval.mode=argmax','sweep:mixing_weight','best:mixing_weight']"])
    assert ablate.expand_jobs(cfg) == ["il seed=0", "il seed=1", "il eval.mode=argmax seed=0",
                                       "il eval.mode=argmax seed=1", "sweep:mixing_weight seed=0",
                                       "best:mixing_weight seed=0", "best:mixing_weight seed=1"]
    one = load_config(["profile=tiny", "ablate.jobs_order=[il,'sweep:mixing_weight']"])
    assert ablate.expand_jobs(one) == ["il", "sweep:mixing_weight"]  # one seed, the config's own
    command = ablate.job_command(cfg, "best:mixing_weight seed=1", ["profile=tiny"], None, ["model.mix_weight=0.6"])
    assert command[3:] == ["+variant=full", "profile=tiny", "seed=1", "model.mix_weight=0.6"]


def test_best_point_reads_the_sweeps_study(tmp_path):
    """best:NAME evaluates the best COMPLETE trial of the sweep's own study (a real Optuna sqlite
    storage where the sweep keeps it) on test."""
    import optuna

    study = optuna.create_study(study_name="mixing_weight-tiny", direction="maximize",
                                storage=f"sqlite:///{tmp_path}/mixing_weight-tiny.optuna.db")
    for weight, success in ((0.0, 0.25), (0.6, 0.75), (1.0, 0.5)):
        study.add_trial(optuna.trial.create_trial(
            params={"model.mix_weight": weight}, value=success,
            distributions={"model.mix_weight": optuna.distributions.FloatDistribution(0.0, 1.0)}))
    assert ablate.best_point("mixing_weight", ["profile=tiny"], tmp_path) == ["model.mix_weight=0.6"]
    # ties go to the variant's own weight (full: 0.8, which its own job evaluates on test), else
    # to the lowest: the report's rule for the chosen weight, whatever order the trials ran in
    for weight in (1.0, 0.8, 0.2):
        study.add_trial(optuna.trial.create_trial(
            params={"model.mix_weight": weight}, value=0.75,
            distributions={"model.mix_weight": optuna.distributions.FloatDistribution(0.0, 1.0)}))
    assert ablate.best_point("mixing_weight", ["profile=tiny"], tmp_path) == ["model.mix_weight=0.8"]
    assert ablate.best_point("mixing_weight", ["profile=tiny", "model.mix_weight=0.5"], tmp_path) == \
        ["model.mix_weight=0.2"]
    with pytest.raises(RuntimeError, match="no COMPLETE trial"):
        optuna.create_study(study_name="mixing_weight-small", storage=f"sqlite:///{tmp_path}/mixing_weight-small.optuna.db")
        ablate.best_point("mixing_weight", ["profile=small"], tmp_path)
    with pytest.raises(SystemExit):  # best: without its sweep fails before any job starts
        ablate.main(_overrides(tmp_path, ["semexp", "best:mixing_weight"]))


def test_a_sweep_is_relaunched_until_its_study_holds_its_trials(tmp_path):
    """A rerun of the ablation skips the sweep job only when relaunching it would add no trial:
    n_trials counted trials (an interrupted FAIL does not count) and none still RUNNING."""
    import optuna

    from navllm.sweep.study import INTERRUPTED

    complete = lambda: ablate.sweep_is_complete("mixing_weight", ["profile=tiny"], tmp_path, 3)  # noqa: E731
    assert not complete()  # no study yet
    study = optuna.create_study(study_name="mixing_weight-tiny", direction="maximize",
                                storage=f"sqlite:///{tmp_path}/mixing_weight-tiny.optuna.db")
    for success in (0.25, 0.5):
        study.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=success))
    interrupted = study.ask()
    interrupted.set_user_attr(INTERRUPTED, True)
    study.tell(interrupted, state=optuna.trial.TrialState.FAIL)
    assert not complete()  # 2 of 3 count
    running = study.ask()
    assert not complete()  # 3 count, but one may still be running (or be replaced)
    study.tell(running, 0.75)
    assert complete()

    # trials made under another default (here: fine-tuning epochs) are not this config's: the
    # sweep is relaunched (and stops, saying what to do), and no best point is read from them
    from navllm.sweep.study import TRIAL_CONFIG, record_config, trial_config

    other = ablate.sweep_config("mixing_weight", ["profile=tiny", "training.finetune.epochs=2"])
    record_config(study, trial_config(other, ["model.mix_weight"], list(other.hydra.sweeper.not_in_trial_config)))
    assert TRIAL_CONFIG in study.user_attrs and not complete()
    with pytest.raises(RuntimeError, match=r"another config \(training.finetune.epochs: 2.0 -> 1.0\)"):
        ablate.best_point("mixing_weight", ["profile=tiny"], tmp_path)


def test_launcher_configs_map_to_submitit_parameters_it_accepts(tmp_path, capsys):
    """hydra/launcher=slurm and submitit_local give submitit parameters that submitit itself
    validates (it names any unknown one); without SLURM here, slurm fails in one line."""
    import shutil

    import submitit

    from navllm.config import load_hydra_config

    assert ablate.submitit_cluster(load_hydra_config(["profile=tiny"]).hydra.launcher) is None  # the default
    for launcher, cluster in (("slurm", "slurm"), ("submitit_local", "local")):
        node = load_hydra_config(["profile=tiny", f"hydra/launcher={launcher}"]).hydra.launcher
        assert ablate.submitit_cluster(node) == cluster
        init, params = ablate.submitit_parameters(cluster, node)
        # AutoExecutor checks every key, other clusters' prefixed ones included
        submitit.AutoExecutor(folder=str(tmp_path / "sub"), cluster="local").update_parameters(**params)
        if cluster == "slurm":  # conf/hydra/launcher/slurm.yaml's values, under submitit's names
            assert params["slurm_partition"] == "gpu" and params["gpus_per_node"] == 1
            assert params["timeout_min"] == 240 and init == {"slurm_max_num_timeout": 0}
    if shutil.which("srun") is None:
        with pytest.raises(SystemExit) as stopped:
            ablate.main([*_overrides(tmp_path, ["semexp"]), "hydra/launcher=slurm"])
        err = capsys.readouterr().err
        assert stopped.value.code == 2 and "hydra/launcher" in err and "Fix:" in err
        assert not (tmp_path / "logs" / "semexp.log").exists()


def test_rounds_put_every_rows_training_first_and_the_sweep_before_the_last_round():
    """small's plan: round 1 (every row on the first 2 test homes, 20 episodes, so every row trains
    first), a part of the sweep after each round but the last, best: on all test episodes after its
    last part (ahead of round 3's rows, so that it starts once the sweep is done), then round 3."""
    from navllm.config import load_config

    cfg = load_config(["profile=small", "ablate.round_homes=[2,6]"])
    rounds = ablate.check_rounds(cfg)
    assert rounds == [20, 60, 200]
    tasks = ablate.plan_rounds(ablate.expand_jobs(cfg), rounds, 6, 60)
    rows = [j for j in cfg.ablate.jobs_order if ablate.job_kind(j) == "row"]
    assert [t.label for t in tasks[:len(rows)]] == [f"{j} round 1" for j in rows]
    assert [t.extra for t in tasks[:len(rows)]] == [("eval.episodes=20",)] * len(rows)
    sweeps = [(i, t.label, t.extra) for i, t in enumerate(tasks) if t.kind == "sweep"]
    assert sweeps == [(len(rows), "sweep:mixing_weight trials 1-3", ("hydra.sweeper.n_trials=3",)),
                      (2 * len(rows) + 1, "sweep:mixing_weight trials 4-6", ("hydra.sweeper.n_trials=6",))]
    best = tasks[2 * len(rows) + 2]
    assert best.label == "best:mixing_weight" and best.extra == ()
    assert [(t.label, t.extra) for t in tasks[-len(rows):]] == [(f"{j} round 3", ()) for j in rows]
    # the work the progress bar counts: every row's 200 test episodes once, 6 trials' val episodes, best's
    assert sum(t.episodes for t in tasks) == 200 * len(rows) + 6 * 60 + 200
    # the mixing sweep's seeded grid (its default): a launch per trial, at the same places
    assert ablate.parallel_sweeps(ablate.expand_jobs(cfg), ["profile=small"]) == {"sweep:mixing_weight"}
    grid = ablate.plan_rounds(ablate.expand_jobs(cfg), rounds, 6, 60, frozenset({"sweep:mixing_weight"}))
    trials = [(i, t.label, t.extra, t.study_trials) for i, t in enumerate(grid) if t.kind == "sweep"]
    launch = ("hydra.sweeper.n_trials=6", "hydra.sweeper.launch_trials=1")
    assert trials == [(len(rows) + n - 1, f"sweep:mixing_weight trial {n}", launch, n) for n in (1, 2, 3)] + \
                     [(2 * len(rows) + n - 1, f"sweep:mixing_weight trial {n}", launch, n) for n in (4, 5, 6)]
    assert sum(t.episodes for t in grid) == sum(t.episodes for t in tasks)
    # one round (tiny's default): the jobs as jobs_order has them, unsplit
    tiny = load_config(["profile=tiny"])
    assert [t.label for t in ablate.plan_rounds(ablate.expand_jobs(tiny), ablate.check_rounds(tiny), 3, 8)] == \
        list(tiny.ablate.jobs_order)
    with pytest.raises(ablate.ConfigError, match="ablate.round_homes"):
        ablate.check_rounds(load_config(["profile=small", "ablate.round_homes=[0]"]))


def _schedule(tmp_path, monkeypatch, sweep: str, first_part: str, first_part_runs_until: str):
    """Play an ablation of il and `sweep` (two trials) in three rounds on two workers, with a
    stand-in for each job's process: the sweep's launch `first_part` runs until the launch
    `first_part_runs_until` starts (30 s at most). The launches' start and end times and commands."""
    starts, ends, commands = {}, {}, {}
    awaited = threading.Event()

    def launch(command, log_path):  # stands in for the job process: the schedule is what is tested
        label = Path(log_path).stem
        starts[label], commands[label] = time.monotonic(), command
        if label == first_part_runs_until:
            awaited.set()
        if label == first_part:
            awaited.wait(timeout=30.0)
        ends[label] = time.monotonic()
        return 0, 0.0

    monkeypatch.setattr(ablate, "run_job", launch)
    overrides = [*_overrides(tmp_path, ["il", f"'{sweep}'"]), "ablate.reuse_check=false",
                 "sim.splits.test.scenes=3", "sim.splits.test.episodes=6", "ablate.round_homes=[1,2]",
                 "ablate.sweep_trials=2", "eval.episodes=6"]
    assert ablate.main(overrides) == 0
    return starts, ends, commands


def test_a_launch_waiting_for_its_chain_holds_no_worker(tmp_path, monkeypatch):
    """Two workers, a TPE sweep's first part long: round 3's row starts while that part runs. The
    sweep's second part, planned before it, waits for the first without taking the free worker."""
    sweep = "sweep:mixing_weight hydra.sweeper.sampler.name=tpe"  # its points depend on the trials before
    prefix = "sweep_mixing_weight_hydra.sweeper.sampler.name=tpe_trials"
    first_part, second_part = f"{prefix}_1-1", f"{prefix}_2-2"
    starts, ends, commands = _schedule(tmp_path, monkeypatch, sweep, first_part, "il_round_3")
    assert set(starts) == {"il_round_1", "il_round_2", "il_round_3", first_part, second_part}
    assert starts["il_round_3"] < ends[first_part] <= starts[second_part]
    assert commands[second_part][-1] == "hydra.sweeper.n_trials=2"  # the study's trials once it is done


def test_a_grid_sweeps_trials_wait_for_no_other_launch(tmp_path, monkeypatch):
    """The mixing sweep's seeded grid gives trial n its point whatever ran before: each trial is a
    launch that waits for nothing, so the second (planned after round 2's row) starts beside the
    first, before round 3's row."""
    first, second = "sweep_mixing_weight_trial_1", "sweep_mixing_weight_trial_2"
    starts, ends, commands = _schedule(tmp_path, monkeypatch, "sweep:mixing_weight", first, second)
    assert set(starts) == {"il_round_1", "il_round_2", "il_round_3", first, second}
    assert starts["il_round_2"] < starts[second] < ends[first]
    assert starts[second] < starts["il_round_3"]
    for part in (first, second):
        assert commands[part][-2:] == ["hydra.sweeper.n_trials=2", "hydra.sweeper.launch_trials=1"]


def test_a_rounds_longest_ready_row_starts_first():
    """Within a round the ready row priced highest starts first (a long evaluation started last
    would leave the other worker idle); untimed rows, a sweep's part and a best point keep plan order."""
    tasks = ablate.plan_rounds(["il", "full", "sweep:mixing_weight"], [20, 200], 2, 10)
    il_1, full_1, sweep, il_2, full_2 = tasks
    before = {il_2: (il_1,), full_2: (full_1,)}
    progress = ablate.Progress(tasks, set(), rounds=2, jobs=2)
    try:
        price = progress.seconds_left
        assert ablate.next_ready(tasks, before, set(), price) is il_1  # untimed: plan order
        progress.seconds_per_episode.update({"il": 1.0, "full": 5.0})
        assert price(full_2) == 180 * 5.0
        assert ablate.next_ready([il_2, full_2], before, {il_1, full_1}, price) is full_2
        assert ablate.next_ready([il_2, full_2], before, {il_1}, price) is il_2  # full's round 1 runs
        assert ablate.next_ready([sweep, il_2, full_2], before, {il_1, full_1}, price) is sweep
    finally:
        progress.close()


def test_a_resumed_ablation_builds_no_superseded_interim_report():
    """Rounds 1 and 2 done before the resume: round 2's report is the one still to read (it is
    rebuilt once round 2's rows are all done, at once here), round 1's is superseded."""
    assert ablate.interim_reports_due({1: 5, 2: 5, 3: 5, 4: 5}) == [1, 2, 3]
    assert ablate.interim_reports_due({1: 0, 2: 0, 3: 5, 4: 5}) == [2, 3]
    assert ablate.interim_reports_due({1: 0, 2: 0, 3: 0, 4: 0}) == []
    assert ablate.interim_reports_due({1: 5}) == []


def test_the_eta_prices_the_work_left_at_each_chains_own_rate(tmp_path):
    """A row's rate is its finished eval's seconds per episode (read from its log), a sweep's its
    part's computed seconds per val episode; a chain not yet timed is priced at the mean of those timed."""
    tasks = ablate.plan_rounds(["il", "full", "sweep:mixing_weight"], [20, 200], 2, 10)
    progress = ablate.Progress(tasks, set(), rounds=2, jobs=2)
    try:
        assert progress.eta({}) == "ETA: once a first job is done"
        il_1, full_1, sweep, il_2, full_2, = tasks
        log = tmp_path / "il.log"
        log.write_text("stage eval         done in 3.0 s (run abc)\nstage eval         done in 40.0 s (run def)\n")
        progress.start(il_1, log)
        progress.end(il_1)  # 40 s for 20 episodes: 2 s an episode
        # full (20 + 180 episodes) and the sweep (20 val episodes) at il's 2 s, il's 180 at its own
        assert progress.eta({}) == f"ETA {tqdm.format_interval((180 + 200 + 20) * 2 / 2)} (2 not yet timed)"
        progress.start(full_1, tmp_path / "full.log")
        (tmp_path / "full.log").write_text("stage eval         done in 100.0 s (run x)\n")
        progress.end(full_1)  # 5 s an episode
        progress.start(sweep, tmp_path / "sweep.log")
        assert progress.round_label() == "round 1/2"  # the sweep's part, after round 1's rows
        progress.start(il_2, tmp_path / "il_2.log")
        assert progress.round_label() == "round 2/2"  # ... beside round 2's rows: the round waited for
        del progress.running[il_2]  # not played here: the ETAs below count it whole
        (tmp_path / "sweep.log").write_text("$ -m navllm.run -m +sweep=mixing_weight\n"
                                            "stage finetune     done in 45.0 s (run y)\n"
                                            "stage eval         done in 15.0 s (run z)\n")
        progress.end(sweep)  # its trials computed 60 s: 3 s a val episode
        assert progress.eta({}) == f"ETA {tqdm.format_interval((180 * 2 + 180 * 5) / 2)}"
        # a running launch's episodes already evaluated are not left
        assert progress.eta({il_2: 90}) == f"ETA {tqdm.format_interval((90 * 2 + 180 * 5) / 2)}"
    finally:
        progress.close()


def test_a_resumed_ablation_prices_its_eta_from_the_rows_already_done(tmp_path):
    """A row done before the resume (its log: the launch that computed it, then a reuse check)
    prices its chain at once; a chain with nothing done is priced at the mean of those timed."""
    tasks = ablate.plan_rounds(["il", "full"], [20, 200], 2, 10)
    il_1, full_1, il_2, full_2 = tasks
    log = tmp_path / "il_round_1.log"
    log.write_text("$ -m navllm.run +variant=il\nstage eval         done in 40.0 s (run a)\n"
                   "[2026-01-01 00:00:00,000][navllm][INFO] - $ -m navllm.run +variant=il  (every stage cached: ...)\n")
    progress = ablate.Progress(tasks, {il_1}, rounds=2, jobs=1, log_paths={t: tmp_path / f"{t.label}.log" for t in tasks}
                               | {il_1: log})
    try:  # il at 2 s an episode; full, not yet timed, at il's rate
        assert progress.eta({}) == f"ETA {tqdm.format_interval((180 + 20 + 180) * 2)} (1 not yet timed)"
    finally:
        progress.close()


def test_a_sweep_part_relaunched_with_its_trials_done_keeps_the_sweeps_price(tmp_path):
    """A resume relaunches a sweep's part whose trials are done: it computes nothing in seconds.
    Its price stays that of the launch that fine-tuned and evaluated, at the resume and after."""
    tasks = ablate.plan_rounds(["full", "sweep:mixing_weight"], [20, 60, 200], 4, 10)
    full_1, sweep_1, full_2, sweep_2, full_3 = tasks
    log = tmp_path / "sweep_1.log"
    log.write_text("$ -m navllm.run -m +sweep=mixing_weight hydra.sweeper.n_trials=2\n"
                   "stage finetune     done in 50.0 s (run a)\nstage eval         done in 10.0 s (run b)\n"
                   "stage finetune     done in 40.0 s (run c)\nstage eval         done in 20.0 s (run d)\n"
                   "$ -m navllm.run -m +sweep=mixing_weight hydra.sweeper.n_trials=2\n"
                   "stage finetune     reused  (run a)\n")
    assert ablate.sweep_seconds_in_log(log) == 120.0
    assert ablate.sweep_seconds_in_log(tmp_path / "missing.log") is None
    progress = ablate.Progress(tasks, {sweep_1}, rounds=3, jobs=1, log_paths={sweep_1: log})
    try:  # 120 s over its 2 trials' 20 val episodes: 6 s an episode, for every chain left
        assert progress.eta({}) == f"ETA {tqdm.format_interval((20 + 40 + 20 + 140) * 6)} (1 not yet timed)"
        progress.start(sweep_1, log)
        with open(log, "a") as out:
            out.write("[2026-01-01 00:00:00,000][HYDRA] study mixing_weight-small: 2 of 2 trials exist\n")
        progress.end(sweep_1)
        assert progress.eta({}) == f"ETA {tqdm.format_interval((20 + 40 + 20 + 140) * 6)} (1 not yet timed)"
        progress.start(sweep_2, tmp_path / "sweep_2.log")  # 20 val episodes, 120 s, of which 50 have run
        now = progress.started_at[sweep_2] + 50.0
        assert progress.eta({}, now) == f"ETA {tqdm.format_interval((20 + 40 + 140) * 6 + 70)} (1 not yet timed)"
        assert progress.eta({}, now + 100.0) == f"ETA {tqdm.format_interval((20 + 40 + 140) * 6)} (1 not yet timed)"
    finally:
        progress.close()


def test_a_jobs_log_keeps_its_attempts_and_progress_reads_the_last(tmp_path):
    """A resumed job appends to its log: the bar and the ETA read only its last attempt."""
    log = tmp_path / "full_round_2.log"
    log.write_text("$ -m navllm.run +variant=full eval.episodes=60\n"
                   "eval episodes:  75%|#######5  | 30/40 [01:00<00:20,  2.0s/ep]\nKilled\n")
    assert ablate.episodes_in_log(log) == 30
    with open(log, "a") as out:
        out.write("[2026-01-01 00:00:00,000][navllm][INFO] - $ -m navllm.run +variant=full eval.episodes=60  "
                  "(every stage cached: checked by navllm.ablate in its process)\n")
    assert ablate.episodes_in_log(log) == 0 and ablate.eval_seconds_in_log(log) is None
    with open(log, "a") as out:
        out.write("$ -m navllm.run +variant=full eval.episodes=60\n"
                  "eval episodes:  25%|##5       | 10/40 [00:20<01:00,  2.0s/ep]\n")
    assert ablate.episodes_in_log(log) == 10 and "30/40" in log.read_text()


def test_the_eta_prices_a_best_point_as_an_evaluation_and_a_covered_sweep_launch_at_nothing(tmp_path):
    """A best point only evaluates (the sweep's trial fine-tuned it): priced at the rows' rate,
    not at the sweep's (fine-tune and val evaluation per val episode). A parallel sweep's launch
    not yet started whose trial the study holds already adds nothing."""
    tasks = ablate.plan_rounds(["full", "sweep:mixing_weight", "best:mixing_weight"], [20, 60, 200], 2, 10,
                               parallel_sweeps=frozenset({"sweep:mixing_weight"}))
    full_1, trial_1, full_2, trial_2, best, full_3 = tasks
    assert [t.study_trials for t in (trial_1, trial_2)] == [1, 2] and best.kind == "best"
    progress = ablate.Progress(tasks, set(), rounds=2, jobs=1)
    try:
        (tmp_path / "full.log").write_text("stage eval         done in 40.0 s (run a)\n")
        progress.start(full_1, tmp_path / "full.log")
        progress.end(full_1)  # 2 s a test episode
        (tmp_path / "trial_1.log").write_text("$ -m navllm.run -m +sweep=mixing_weight\n"
                                              "stage finetune     done in 90.0 s (run b)\n"
                                              "stage eval         done in 10.0 s (run c)\n")
        progress.start(trial_1, tmp_path / "trial_1.log")
        progress.end(trial_1)  # 10 s a val episode
        left = (40 + 140) * 2 + 200 * 2  # full's rounds 2 and 3, the best point: at full's rate
        assert progress.eta({}) == f"ETA {tqdm.format_interval(10 * 10 + left)}"
        progress.trials_held["sweep:mixing_weight"] = 2  # trial 1's launch ran the study's 2nd trial too
        assert progress.eta({}) == f"ETA {tqdm.format_interval(left)}"
        progress.trials_held["sweep:mixing_weight"] = 1
        progress.start(trial_2, tmp_path / "trial_2.log")  # running: priced by its time so far
        now = progress.started_at[trial_2] + 30.0
        assert progress.eta({}, now) == f"ETA {tqdm.format_interval(70 + left)}"
    finally:
        progress.close()
