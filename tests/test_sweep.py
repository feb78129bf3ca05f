"""navllm's Optuna sweeper end to end: real Hydra processes, real Optuna storages (sqlite,
PostgreSQL), real MLflow stores (sqlite file, tracking server).

The job is tests/sweep_app/app.py, a tiny Hydra app that follows the same protocol as
navllm.run (reporter(cfg) per block, TrialPruned propagates, returns a metrics mapping),
so each trial takes milliseconds; the sweeper is the real plugin.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pytest
import yaml
from omegaconf import OmegaConf
from optuna.trial import TrialState

from conftest import running_mlflow_server
from navllm.sweep import Reporter, reporter
from navllm.sweep.space import ACCEPTED_FORMS, SearchSpaceError, parse_space
from navllm.sweep.study import make_pruner, make_sampler, resolve_storage
from navllm.tracking.mlflow_store import prepare_store

REPO = Path(__file__).resolve().parents[1]
APP = REPO / "tests" / "sweep_app" / "app.py"
TIMEOUT = 180

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


# --- helpers ---------------------------------------------------------------------------


def env() -> dict:
    e = dict(os.environ)
    e.update(HYDRA_FULL_ERROR="1", MLFLOW_DISABLE_TELEMETRY="true", DO_NOT_TRACK="1")
    e.pop("MLFLOW_TRACKING_URI", None)
    return e


def sweep_cmd(*overrides: str) -> list[str]:
    return [sys.executable, str(APP), "-m", "+sweep=quad", *overrides]


def run_sweep(cwd: Path, *overrides: str, ok: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        sweep_cmd(*overrides), cwd=cwd, env=env(), capture_output=True, text=True,
        timeout=TIMEOUT,
    )
    if ok and proc.returncode != 0:
        pytest.fail(f"sweep failed (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def load(storage: str, name: str = "quad") -> optuna.Study:
    return optuna.load_study(study_name=name, storage=storage)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def mlflow_runs(uri: str, experiment: str = "navllm-sweeptest"):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment} in {uri}"
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if r.data.tags.get("navllm.stage") == "sweep"]
    children = [r for r in runs if r.data.tags.get("navllm.stage") != "sweep"]
    return client, parents, children


def assert_parent_and_children(uri: str, n_parents: int, n_children: int) -> None:
    client, parents, children = mlflow_runs(uri)
    assert len(parents) == n_parents
    for p in parents:
        assert p.data.tags["navllm.sweep"] == "quad"
        assert p.info.status == "FINISHED"
    ids = {p.info.run_id for p in parents}
    assert len(children) == n_children
    assert all(c.data.tags.get("mlflow.parentRunId") in ids for c in children)


def _fast_dir(prefix: str) -> Path:
    """A fresh directory on tmpfs when there is one: sqlite commits fsync, and on this kind
    of VM disk that costs ~30 ms each, which would dominate the sweeps' run time."""
    shm = Path("/dev/shm")
    base = shm if shm.is_dir() and os.access(shm, os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix=prefix, dir=base))


@pytest.fixture
def work():
    path = _fast_dir("navllm-sweep-test-")
    yield path
    shutil.rmtree(path, ignore_errors=True)


# --- search space, sampler, pruner, reporter (in-process) ------------------------------


def test_search_space_syntax():
    dims = {d.name: d for d in parse_space({
        "model.mix_weight": "float(0.0, 1.0)",
        "++training.lr": "log_float(1e-5, 1e-2)",
        "policy": {"layers": "int(1, 4, step=1)", "backbone": "choice(resnet, vit, 'a b', 3)"},
        "eval.t": "float(0, 1, step=0.25)",
        "n": "log_int(8, 64)",
    })}
    assert set(dims) == {"model.mix_weight", "training.lr", "policy.layers", "policy.backbone",
                         "eval.t", "n"}
    assert dims["training.lr"].override(0.001) == "++training.lr=0.001"
    assert dims["policy.backbone"].choices == ("resnet", "vit", "a b", 3)
    assert dims["policy.backbone"].override("a b") == "policy.backbone='a b'"
    assert dims["policy.layers"].override(2) == "policy.layers=2"


@pytest.mark.parametrize("spec, why", [
    ("uniform(0, 1)", "unknown distribution"),
    ("float(1, 0)", "low is greater than high"),
    ("float(0)", "exactly two bounds"),
    ("int(0.5, 2)", "integer bounds"),
    ("log_float(0, 1)", "low > 0"),
    ("choice()", "at least one value"),
    ("0.5", "not a call"),
    ("float(0, 1, log=True)", "unexpected keyword"),
    (0.5, "expected a string"),
])
def test_bad_search_space_names_the_param_and_the_forms(spec, why):
    with pytest.raises(SearchSpaceError) as err:
        parse_space({"model.mix_weight": spec})
    text = str(err.value)
    assert "hydra.sweeper.params.model.mix_weight" in text
    assert why in text
    assert all(form in text for form in ACCEPTED_FORMS)


def test_samplers_pruners_and_storage_defaults(work):
    assert isinstance(make_sampler({"name": "random", "seed": 1}, 3), optuna.samplers.RandomSampler)
    assert isinstance(make_sampler({"name": "tpe"}), optuna.samplers.TPESampler)
    assert isinstance(make_pruner({"name": "median"}), optuna.pruners.MedianPruner)
    assert isinstance(make_pruner({"name": "none"}), optuna.pruners.NopPruner)
    with pytest.raises(ValueError, match="use one of tpe, random"):
        make_sampler({"name": "cmaes"})
    with pytest.raises(ValueError, match="use one of median, percentile, none"):
        make_pruner({"name": "hyperband"})
    assert resolve_storage(None, "s", work) == f"sqlite:///{work}/s.optuna.db"
    assert resolve_storage("sqlite:///x/y.db", "s", work) == f"sqlite:///{work}/x/y.db"
    pg = "postgresql+psycopg2://u@h:5432/db"
    assert resolve_storage(pg, "s", work) == pg


def test_reporter_is_a_no_op_outside_a_sweep():
    from omegaconf import OmegaConf

    rep = reporter(OmegaConf.create({"eval": {"block_size": 10}}))
    assert type(rep) is Reporter and not rep.active
    rep.report(10, 0.0)  # never raises
    assert rep.should_prune() is False


# --- sweeps on the default storage -----------------------------------------------------


def test_sweep_default_storage_resume_and_mlflow_children(work):
    run_sweep(work, "hydra.sweeper.n_trials=3", "child_runs=true")
    db = work / "quad.optuna.db"  # default storage: named after the study, launch dir
    assert db.exists() and (work / "mlflow.db").exists()
    storage = f"sqlite:///{db}"
    trials = load(storage).trials
    assert [t.number for t in trials] == [0, 1, 2]
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert len({(t.params["x"], t.params["arch"]) for t in trials}) == 3
    for t in trials:  # the job's returned metrics, and its output dir = its trial number
        assert t.user_attrs["metrics.spl"] == pytest.approx(t.value / 2)
        assert Path(t.user_attrs["navllm.job_dir"]).name == str(t.number)
        assert len(t.intermediate_values) == 3
    results = yaml.safe_load((work / "multirun" / "optimization_results.yaml").read_text())
    best = max(trials, key=lambda t: t.value)
    assert results["best_trial"] == best.number and results["best_params"] == best.params

    uri = f"sqlite:///{work / 'mlflow.db'}"
    client, parents, children = mlflow_runs(uri)
    (parent,) = parents
    assert parent.data.tags["navllm.sweep"] == "quad"
    assert parent.data.tags["best.trial_number"] == str(best.number)
    assert parent.data.params["space.x"] == "float(0.0, 1.0)"
    history = client.get_metric_history(parent.info.run_id, "trial_value")
    assert sorted((m.step, m.value) for m in history) == [(t.number, t.value) for t in trials]
    assert len(children) == 3
    assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parent.info.run_id}
    assert sorted(float(c.data.params["x"]) for c in children) == sorted(
        t.params["x"] for t in trials)

    # Relaunch with a larger total: adds trials 3 and 4 to the same study.
    run_sweep(work, "hydra.sweeper.n_trials=5", "hydra.sweep.dir=multirun2")
    again = load(storage).trials
    assert [t.number for t in again] == [0, 1, 2, 3, 4]
    assert [t.params for t in again[:3]] == [t.params for t in trials]
    assert len({t.params["x"] for t in again}) == 5
    # The same command once more: the study already holds n_trials, nothing runs.
    proc = run_sweep(work, "hydra.sweeper.n_trials=5", "hydra.sweep.dir=multirun3")
    assert len(load(storage).trials) == 5
    assert "5 of 5 trials exist" in proc.stdout + proc.stderr
    assert_parent_and_children(uri, n_parents=3, n_children=3)


def test_a_study_made_under_another_config_is_refused_and_kept(work):
    run_sweep(work, "hydra.sweeper.n_trials=2")
    db = work / "quad.optuna.db"
    storage = f"sqlite:///{db}"
    recorded = json.loads(load(storage).user_attrs["navllm.trial_config"])
    assert recorded["blocks"] == 3 and "x" not in recorded and "hydra" not in recorded  # x is searched

    # Another default under the same study name: its trials are not this config's, so the
    # sweep stops before any trial, in one line that names the key and the fix
    proc = subprocess.run(sweep_cmd("hydra.sweeper.n_trials=4", "blocks=4", "hydra.sweep.dir=multirun2"),
                          cwd=work, env={**env(), "HYDRA_FULL_ERROR": "0"}, capture_output=True, text=True,
                          timeout=TIMEOUT)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert "blocks: 3 -> 4" in err[-1] and f"mv {db} {db}.old" in err[-1] and "study_name=quad-2" in err[-1]
    assert [t.state for t in load(storage).trials] == [TrialState.COMPLETE] * 2  # nothing lost
    # a key no result depends on (hydra.sweeper.not_in_trial_config) keeps the study
    run_sweep(work, "hydra.sweeper.n_trials=3", "sleep=0.01", "hydra.sweep.dir=multirun3")
    assert len(load(storage).trials) == 3

    # moved aside as the message says, the new config gets a study of its own
    db.rename(work / "quad.optuna.db.old")
    run_sweep(work, "hydra.sweeper.n_trials=1", "blocks=4", "hydra.sweep.dir=multirun4")
    assert json.loads(load(storage).user_attrs["navllm.trial_config"])["blocks"] == 4


def test_enqueued_points_run_first_and_once(work):
    run_sweep(work, "hydra.sweeper.n_trials=2", "hydra.sweeper.enqueue=[{x:0.25}]")
    storage = f"sqlite:///{work / 'quad.optuna.db'}"
    trials = load(storage).trials
    assert trials[0].params["x"] == 0.25 and trials[1].params["x"] != 0.25
    # Relaunched with the same point: the study holds it already, so it is not added again.
    run_sweep(work, "hydra.sweeper.n_trials=3", "hydra.sweeper.enqueue=[{x:0.25}]", "hydra.sweep.dir=multirun2")
    xs = [t.params["x"] for t in load(storage).trials]
    assert len(xs) == 3 and xs.count(0.25) == 1

    proc = run_sweep(work, "hydra.sweeper.enqueue=[{nosuch:1}]", "hydra.sweep.dir=multirun3", ok=False)
    assert proc.returncode != 0 and "hydra.sweeper.enqueue[0]" in proc.stdout + proc.stderr


def test_failed_trial_is_recorded_and_the_sweep_goes_on(work):
    prepare_store(f"sqlite:///{work}/mlflow.db")  # skip the schema migrations
    run_sweep(work, "hydra.sweeper.n_trials=3", "fail_trial=1")
    trials = load(f"sqlite:///{work / 'quad.optuna.db'}").trials
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.COMPLETE]
    assert "deliberate failure of trial 1" in trials[1].user_attrs["navllm.fail_reason"]
    client, (parent,), _ = mlflow_runs(f"sqlite:///{work / 'mlflow.db'}")
    states = client.get_metric_history(parent.info.run_id, "trial_state")
    assert sorted((m.step, m.value) for m in states) == [(0, 1.0), (1, 3.0), (2, 1.0)]


def test_pruner_prunes_across_processes(work):
    """Median pruning with parallel joblib trials: TrialPruned is raised in a worker
    process and comes back to the sweeper through Hydra's JobReturn."""
    prepare_store(f"sqlite:///{work}/mlflow.db")  # skip the schema migrations
    run_sweep(
        work, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
        "hydra.sweeper.n_trials=8", "hydra.sweeper.pruner.name=median",
        "hydra.sweeper.pruner.n_startup_trials=1", "blocks=4",
    )
    trials = load(f"sqlite:///{work / 'quad.optuna.db'}").trials
    assert len(trials) == 8
    states = [t.state for t in trials]
    assert TrialState.PRUNED in states and TrialState.COMPLETE in states, states
    assert TrialState.FAIL not in states
    for t in trials:
        if t.state == TrialState.PRUNED:  # stopped at its first block
            assert len(t.intermediate_values) < 4
        else:
            assert len(t.intermediate_values) == 4
    # the pruned ones are the bad ones: below the best complete trial before them
    for t in trials:
        if t.state == TrialState.PRUNED:
            first = min(t.intermediate_values)
            done = [c.value for c in trials if c.state == TrialState.COMPLETE and c.number < t.number]
            assert t.intermediate_values[first] < max(done)


def _running_trials(db: Path, n_params: int = 2) -> list[int]:
    """Numbers of the RUNNING trials whose whole point is drawn, all `n_params` of the quad
    sweep's parameters (Optuna creates a trial RUNNING and writes its parameters one by one,
    as the sweeper suggests them: a signal between two would stop a half-drawn point), read
    with one short sqlite query (no Optuna storage left open beside the sweeper's)."""
    import sqlite3

    if not db.exists():
        return []
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
    try:
        return [n for (n,) in conn.execute(
            "SELECT number FROM trials WHERE state = 'RUNNING' AND "
            "(SELECT COUNT(*) FROM trial_params WHERE trial_params.trial_id = trials.trial_id) = ? "
            "ORDER BY number", (n_params,))]
    except sqlite3.OperationalError:  # schema not created yet
        return []
    finally:
        conn.close()


def _start_and_stop(work: Path, sig: int, number: int) -> None:
    """Start a sweep of slow trials, wait until trial `number` runs, send `sig`."""
    log = open(work / f"stopped-{number}.log", "w")
    proc = subprocess.Popen(sweep_cmd("hydra.sweeper.n_trials=2", "sleep=1", "blocks=60"),
                            cwd=work, env=env(), stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if _running_trials(work / "quad.optuna.db") == [number]:
                break
            time.sleep(0.5)
        else:
            pytest.fail(f"trial {number} never ran (sweep rc {proc.poll()})")
        proc.send_signal(sig)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the sweep ignored signal {sig}:\n"
                        + (work / f"stopped-{number}.log").read_text()[-5000:])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()


def test_interrupted_trials_are_marked_and_replaced(work):
    """A sweeper killed -9 leaves its trial RUNNING: the next launch on this host marks it
    interrupted. A sweeper stopped by SIGTERM marks its own trial. Interrupted trials are
    FAIL but do not count towards n_trials, and the next trial retries the interrupted point,
    so relaunching completes the sweep as if nothing had stopped it."""
    prepare_store(f"sqlite:///{work}/mlflow.db")  # skip the schema migrations
    _start_and_stop(work, signal.SIGKILL, number=0)
    _start_and_stop(work, signal.SIGTERM, number=1)
    run_sweep(work, "hydra.sweeper.n_trials=2", "blocks=60")  # the same config, without the sleep
    trials = load(f"sqlite:///{work / 'quad.optuna.db'}").trials
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.FAIL,
                                         TrialState.COMPLETE, TrialState.COMPLETE]
    assert "is gone" in trials[0].user_attrs["navllm.fail_reason"]
    assert "stopped before the job returned" in trials[1].user_attrs["navllm.fail_reason"]
    assert all(t.user_attrs["navllm.interrupted"] for t in trials[:2])
    assert trials[1].params == trials[2].params == trials[0].params  # the same point, retried
    _, parents, _ = mlflow_runs(f"sqlite:///{work / 'mlflow.db'}")
    statuses = sorted(p.info.status for p in parents)
    assert statuses == ["FINISHED", "KILLED", "RUNNING"], \
        f"{statuses}; the SIGTERM launch's log:\n" + (work / "stopped-1.log").read_text()[-5000:]


def test_an_interrupted_point_is_retried_once_and_not_while_it_waits_or_runs():
    from hydra_plugins.navllm_optuna_sweeper._impl import retry_point

    study = optuna.create_study()
    point = {"x": 1.0}
    assert retry_point(study, point)                      # enqueued: WAITING
    assert not retry_point(study, point)                  # a second interrupted copy of it
    trial = study.ask()                                   # a worker takes it: RUNNING
    assert not retry_point(study, point)
    trial.suggest_float("x", 0.0, 2.0)
    assert not retry_point(study, point)                  # RUNNING, its params set
    assert retry_point(study, {"x": 0.5})                 # another point
    study.tell(trial, 1.0)
    assert retry_point(study, point)                      # done: a new interruption retries it
    assert [t.state for t in study.trials] == [TrialState.COMPLETE, TrialState.WAITING, TrialState.WAITING]


def test_a_sigterm_inside_the_sweepers_storage_writes_unwinds_after_them():
    """A SIGTERM that lands while the sweeper writes its study (admitting or telling trials)
    waits for the write to finish, then unwinds the sweep as anywhere else."""
    from hydra_plugins.navllm_optuna_sweeper._impl import _SigtermUnwinds

    previous = signal.getsignal(signal.SIGTERM)
    sigterm = _SigtermUnwinds()
    try:
        written = []
        with pytest.raises(SystemExit) as stopped:
            with sigterm.deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)  # the handler has run: the write goes on all the same
                written.append("the whole write")
        assert written == ["the whole write"] and stopped.value.code == 128 + signal.SIGTERM
        with pytest.raises(SystemExit):  # outside a write it unwinds at once
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    finally:
        sigterm.hold()
        signal.signal(signal.SIGTERM, previous)


def test_bad_configs_fail_before_any_trial(work):
    proc = run_sweep(work, "hydra.sweeper.params.x='uniform(0,1)'", ok=False)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert "hydra.sweeper.params.x" in out and "float(low, high)" in out

    proc = run_sweep(work, "x=0.1,0.2", ok=False)
    assert proc.returncode != 0 and "hydra.sweeper.params" in proc.stdout + proc.stderr

    proc = run_sweep(work, "hydra.sweeper.params.nosuch='float(0, 1)'", ok=False)
    assert proc.returncode != 0 and "nosuch" in proc.stdout + proc.stderr
    assert not (work / "quad.optuna.db").exists()  # no study, no FAIL trials


# --- many machines: PostgreSQL storage, MLflow tracking server -------------------------


# postgres_url: the throw-away PostgreSQL cluster of tests/conftest.py


def test_two_workers_share_one_postgres_study(work, postgres_url):
    """Two sweep processes at once on one study, same sweep dir: exactly n_trials trials,
    every trial run once, with its own params and its own output dir."""
    prepare_store(f"sqlite:///{work}/mlflow.db")  # skip the schema migrations
    n = 8
    args = sweep_cmd(f"hydra.sweeper.storage={postgres_url}", f"hydra.sweeper.n_trials={n}",
                     "hydra.sweeper.study_name=pg-two", "sleep=0.15", "child_runs=true")
    workers = [subprocess.Popen(args, cwd=work, env=env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outs = []
    try:
        for w in workers:
            outs.append(w.communicate(timeout=TIMEOUT)[0])
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
                w.wait()
    assert [w.returncode for w in workers] == [0, 0], "\n\n".join(outs)

    trials = load(postgres_url, "pg-two").trials
    assert sorted(t.number for t in trials) == list(range(n))
    assert all(t.state == TrialState.COMPLETE for t in trials), [t.state for t in trials]
    assert len({(t.params["x"], t.params["arch"]) for t in trials}) == n
    assert len({t.user_attrs["navllm.worker"] for t in trials}) == 2, "both workers ran trials"
    for t in trials:  # each trial's job ran once, in its own dir, with that trial's params
        overrides = yaml.safe_load(
            (Path(t.user_attrs["navllm.job_dir"]) / ".hydra" / "overrides.yaml").read_text())
        assert f"++optuna.trial_number={t.number}" in overrides
        assert f"x={t.params['x']!r}" in overrides
    uri = f"sqlite:///{work / 'mlflow.db'}"
    _, parents, children = mlflow_runs(uri)
    assert len(parents) == 2 and len(children) == n
    by_parent = {p.info.run_id: 0 for p in parents}
    for c in children:
        by_parent[c.data.tags["mlflow.parentRunId"]] += 1
    assert sorted(by_parent.values()) == sorted(
        sum(t.user_attrs["navllm.worker"] == w for t in trials)
        for w in {t.user_attrs["navllm.worker"] for t in trials})


@pytest.fixture
def mlflow_server(work):
    """`mlflow server` on a free port in front of a copy of the template sqlite store."""
    prepare_store(f"sqlite:///{work}/server.db")  # skip the schema migrations
    with running_mlflow_server(f"sqlite:///{work / 'server.db'}", work, env()) as url:
        yield url


def test_sweep_tracks_to_an_mlflow_server(work, mlflow_server):
    run_sweep(work, "hydra.sweeper.n_trials=2", "child_runs=true",
              f"tracking.uri={mlflow_server}")
    assert not (work / "mlflow.db").exists()  # everything went to the server
    assert_parent_and_children(mlflow_server, n_parents=1, n_children=2)


# --- navllm's own sweep definitions and launcher configs -------------------------------


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from navllm.config import register_schemas

    register_schemas()  # the conf/ YAML files name them in their defaults lists
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=True)


@pytest.mark.parametrize("path", sorted((REPO / "sweeps").glob("*.yaml")), ids=lambda p: p.stem)
def test_sweep_definitions_parse(path):
    spec = yaml.safe_load(path.read_text())
    sweeper = spec["hydra"]["sweeper"]
    assert "override /hydra/sweeper" in str(spec["defaults"])
    parse_space(sweeper["params"])
    make_sampler(sweeper.get("sampler", {}))
    make_pruner(sweeper.get("pruner", {}))
    assert sweeper["direction"] in ("maximize", "minimize")


def test_mixing_weight_sweep_composes_from_any_directory(work, monkeypatch):
    monkeypatch.chdir(work)
    cfg = _compose(["+sweep=mixing_weight", "profile=tiny", "hydra.sweeper.n_trials=3",
                    "hydra.sweeper.params.model.mix_weight='float(0.2, 0.9)'"])
    sw = cfg.hydra.sweeper
    assert sw._target_.endswith("NavllmOptunaSweeper")
    assert sw.study_name == "mixing_weight-tiny" and sw.n_trials == 3
    (dim,) = parse_space(OmegaConf.to_container(sw.params))
    assert (dim.key, dim.low, dim.high) == ("model.mix_weight", 0.2, 0.9)
    assert cfg.model.mix_weight is not None  # the variant the sweep picks defines it


def test_launcher_configs_compose():
    parallel = _compose(["hydra/launcher=local_parallel"]).hydra.launcher
    slurm = _compose(["hydra/launcher=slurm"]).hydra.launcher
    assert parallel._target_.endswith("JoblibLauncher") and parallel.n_jobs == 2
    assert slurm._target_.endswith("SlurmLauncher")
    assert slurm.partition and slurm.timeout_min and slurm.gpus_per_node == 1
    assert slurm.cpus_per_task and slurm.array_parallelism == 4


def test_a_sweep_without_a_complete_trial_fails(work):
    proc = run_sweep(work, "hydra.sweeper.n_trials=1", "fail_trial=0", ok=False)
    assert proc.returncode != 0 and "no COMPLETE trial" in proc.stdout + proc.stderr
    assert [t.state for t in load(f"sqlite:///{work / 'quad.optuna.db'}").trials] == [TrialState.FAIL]


def test_a_range_outside_the_parameters_domain_fails_before_any_trial(tmp_path):
    """navllm's sweeper composes a job at each edge of the range and checks it (navllm.validate)."""
    proc = subprocess.run(
        [sys.executable, "-m", "navllm.run", "-m", "+sweep=mixing_weight", "profile=tiny",
         "hydra.sweeper.params.model.mix_weight='float(0.5, 1.5)'", f"cache_dir={tmp_path}/cache",
         f"tracking.uri=sqlite:///{tmp_path}/mlflow.db"],
        cwd=tmp_path, env={**env(), "HYDRA_FULL_ERROR": "0"}, capture_output=True, text=True, timeout=TIMEOUT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert "hydra.sweeper.params.model.mix_weight=float(0.5, 1.5)" in out and "model.mix_weight=1.5" in out
    assert "Traceback" not in out
    assert not list(tmp_path.glob("*.optuna.db")) and not (tmp_path / "cache").exists()


def test_grid_sampler_covers_the_range_and_the_study_names_its_metric(work):
    run_sweep(work, "hydra.sweeper.n_trials=6", "hydra.sweeper.sampler.name=grid",
              "hydra.sweeper.sampler.points=3", "hydra.sweeper.params.arch='choice(a, b)'")
    study = load(f"sqlite:///{work / 'quad.optuna.db'}")
    points = sorted((t.params["x"], t.params["arch"]) for t in study.trials)
    assert points == [(x, a) for x in (0.0, 0.5, 1.0) for a in ("a", "b")]
    assert study.metric_names == ["success"]


def test_two_launches_with_launch_trials_share_a_grid_and_end_with_its_trials(work):
    """navllm.ablate's parallel sweep parts: two launches at once, each adding at most 3 of the
    study's 6 trials (hydra.sweeper.launch_trials), end with the trials one launch of 6 gives:
    a seeded grid gives trial n its point whatever ran beside it."""
    grid = ["hydra.sweeper.sampler.name=grid", "hydra.sweeper.sampler.seed=0", "hydra.sweeper.sampler.points=6"]
    alone = work / "alone"
    alone.mkdir()
    run_sweep(alone, "hydra.sweeper.n_trials=6", *grid)
    expected = [(t.number, t.params["x"]) for t in load(f"sqlite:///{alone / 'quad.optuna.db'}").trials]

    args = sweep_cmd("hydra.sweeper.n_trials=6", "hydra.sweeper.launch_trials=3", "sleep=0.3", *grid)
    parts = [subprocess.Popen([*args, f"hydra.sweep.dir=multirun{i}"], cwd=work, env=env(),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    outs = [part.communicate(timeout=TIMEOUT)[0] for part in parts]
    assert [part.returncode for part in parts] == [0, 0], "\n\n".join(outs)
    trials = load(f"sqlite:///{work / 'quad.optuna.db'}").trials
    assert [(t.number, t.params["x"]) for t in trials] == expected
    assert all(t.state == TrialState.COMPLETE for t in trials)
    by_worker = {}
    for t in trials:
        by_worker[t.user_attrs["navllm.worker"]] = by_worker.get(t.user_attrs["navllm.worker"], 0) + 1
    assert sorted(by_worker.values()) == [3, 3], by_worker
    # a third launch adds nothing: the study holds its n_trials
    proc = run_sweep(work, "hydra.sweeper.n_trials=6", "hydra.sweeper.launch_trials=3", *grid,
                     "hydra.sweep.dir=multirun2")
    assert "6 of 6 trials exist" in proc.stdout + proc.stderr and len(load(f"sqlite:///{work / 'quad.optuna.db'}").trials) == 6


def test_grid_space_spreads_each_kind():
    from navllm.sweep.space import parse_space
    from navllm.sweep.study import grid_space

    dims = parse_space({"a": "float(0, 1)", "b": "log_float(0.001, 0.1)", "c": "int(1, 4)",
                        "d": "choice(x, y)", "e": "float(0, 1, step=0.25)"})
    space = grid_space(dims, 3)
    assert space["a"] == [0.0, 0.5, 1.0] and space["c"] == [1, 2, 4] and space["d"] == ["x", "y"]
    assert space["b"] == pytest.approx([0.001, 0.01, 0.1]) and space["e"] == [0.0, 0.5, 1.0]
