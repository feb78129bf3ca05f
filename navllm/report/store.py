"""Reading eval runs back from the MLflow store, and choosing the runs each table row shows.

Selection rule (`SELECTION_RULE`, printed in every report): a row is a variant evaluated in
one mode; it takes the FINISHED, non-sweep-trial eval runs of that variant whose eval identity
(tags `navllm.eval.split`, `.world`, `.episodes`, `.max_steps`, `.mode`) is the profile's: split
`test`, the composed config's `eval.episodes` and `eval.max_steps`, the row's mode. One run per
training seed (`navllm.seed`; the latest by start time); the seeds are aggregated. All rows
share one test world key, else `ReportError` names the runs. The mixing figure reads the sweep
trials (split `val`) the same way, and the chosen weight's test run.
"""
from __future__ import annotations

import copy
import json
import logging
import math
import os
import tempfile
from collections import defaultdict
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar
from urllib.parse import urlparse

import pandas as pd
import yaml
from mlflow.entities import Run, ViewType
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from navllm.report.paper import OURS, ROWS, Row

log = logging.getLogger(__name__)

SELECTION_RULE = (
    "Each row is a variant evaluated in one mode. Its runs are the FINISHED eval runs (tag "
    "`navllm.stage=eval`, `navllm.variant=<variant>`) of this profile's experiment that are not "
    "sweep trials (no `mlflow.parentRunId`), have their `episodes.csv`, and whose eval identity "
    "matches the profile's defaults: `navllm.eval.split=test`, `navllm.eval.episodes` and "
    "`navllm.eval.max_steps` equal to the composed config's `eval.episodes` / `eval.max_steps`, "
    "`navllm.eval.mode` the row's mode (IL, RL, RL_Ft: sampled; SemExp and the NavLLM variants: "
    "argmax; the extra rows IL (argmax) and Ours (sampled) the other one); for `full` only runs "
    "at the default mixing weight (param `agent.mix_weight`). A run with any other eval "
    "override (fewer episodes, another split, max_steps or mode) never becomes a row; runs "
    "logged before the identity tags existed match no identity. Of several runs with the same "
    "training seed (`navllm.seed`) the latest by start time counts; the seeds are aggregated. "
    "Every row's runs must share one test world key (`navllm.eval.world`), else the report "
    "stops naming the runs. The mixing figure uses the sweep trials of `full` (runs with "
    "`mlflow.parentRunId`) on `val` (identity: split `val`, the composed `eval.episodes` / "
    "`eval.max_steps` for `eval.split=val`, mode argmax; one val world key), one point per "
    "weight, and the chosen weight's test run (the best val success; of tied weights the default, "
    "else the lowest: the rule of the ablation's `best:` job). Every one of these runs is the composed "
    "config's: its eval stage key (tag `navllm.cache_key`) is the one the config composed now "
    "(`+variant=<variant>`, the launch's overrides, the row's identity, seed and weight) gives, so "
    "a run trained or evaluated under other settings (another fine-tuning budget, say) is never "
    "a row or a point of the mixing or the data-scale figure (`report.composed_runs_only=false` "
    "takes them by identity alone)."
)
PARENT_TAG = "mlflow.parentRunId"
PROGRESS_ENV = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
MIX_WEIGHT_PARAM = "agent.mix_weight"
EVAL_TAG = "navllm.eval."  # the eval identity tags the eval stage writes
IDENTITY_KEYS = ("split", "world", "episodes", "max_steps", "mode")


def _as_int(value: str | None) -> int | None:
    try:
        return int(float(value))
    except (TypeError, ValueError):
        return None


_STUDY_OF_PARENT: dict[str, str] = {}  # a sweep's parent run id -> its study name (runs never change it)
MIXING_SWEEP = "mixing_weight"  # the study names of sweeps/mixing_weight.yaml start so


class ReportError(RuntimeError):
    """The store cannot give a report: the message says which command fills it."""


@dataclass
class EvalRun:
    """One eval run and (lazily, downloaded once) its artifacts."""

    run: Run
    client: MlflowClient = field(repr=False)
    scratch: Path = field(repr=False)

    @property
    def run_id(self) -> str:
        return self.run.info.run_id

    @property
    def tags(self) -> dict[str, str]:
        return self.run.data.tags

    @property
    def params(self) -> dict[str, str]:
        return self.run.data.params

    @property
    def metrics(self) -> dict[str, float]:
        return self.run.data.metrics

    @property
    def variant(self) -> str:
        return self.tags.get("navllm.variant", "none")

    @property
    def start_time(self) -> int:
        return int(self.run.info.start_time or 0)

    @property
    def is_sweep_trial(self) -> bool:
        return bool(self.tags.get(PARENT_TAG))

    def sweep_study(self) -> str:
        """The Optuna study a sweep trial belongs to (its parent run's `navllm.sweep` tag, e.g.
        "mixing_weight-small"); "" for a run outside a sweep."""
        parent = self.tags.get(PARENT_TAG)
        if not parent:
            return ""
        if parent not in _STUDY_OF_PARENT:
            _STUDY_OF_PARENT[parent] = self.client.get_run(parent).data.tags.get("navllm.sweep", "")
        return _STUDY_OF_PARENT[parent]

    @property
    def mix_weight(self) -> float | None:
        return mix_weight_of(self.params)

    @property
    def seed(self) -> str:
        return self.tags.get("navllm.seed", "?")

    @property
    def world_key(self) -> str | None:
        return self.tags.get(EVAL_TAG + "world")

    @property
    def identity(self) -> dict[str, str] | None:
        """split, world, episodes, max_steps, mode from the `navllm.eval.*` tags; None for a
        run logged before they existed (it matches no identity)."""
        found = {k: self.tags.get(EVAL_TAG + k) for k in IDENTITY_KEYS}
        return None if any(v is None for v in found.values()) else found

    def matches(self, split: str, episodes: int, max_steps: int, mode: str) -> bool:
        ident = self.identity
        return ident is not None and ident["split"] == split and ident["mode"] == mode and \
            _as_int(ident["episodes"]) == int(episodes) and _as_int(ident["max_steps"]) == int(max_steps)

    def describe(self) -> str:
        ident = self.identity
        if ident is None:
            return f"run {self.run_id} ({self.variant}, seed {self.seed}, no eval-identity tags)"
        return (f"run {self.run_id} ({self.variant}, seed {self.seed}, split={ident['split']} "
                f"episodes={ident['episodes']} max_steps={ident['max_steps']} mode={ident['mode']} "
                f"world={ident['world']})")

    @property
    def upstream(self) -> dict[str, str]:
        prefix = "navllm.upstream."
        return {k[len(prefix):]: v for k, v in sorted(self.tags.items()) if k.startswith(prefix)}

    def _download(self, name: str) -> Path | None:
        dst = self.scratch / self.run_id
        dst.mkdir(parents=True, exist_ok=True)
        quiet = os.environ.get(PROGRESS_ENV)
        os.environ[PROGRESS_ENV] = "false"  # one small file per call: no progress bars
        try:
            return Path(self.client.download_artifacts(self.run_id, name, str(dst)))
        except (MlflowException, OSError) as exc:
            log.warning("run %s: no artifact %s (%s)", self.run_id, name, exc)
            return None
        finally:
            if quiet is None:
                os.environ.pop(PROGRESS_ENV, None)
            else:
                os.environ[PROGRESS_ENV] = quiet

    @cached_property
    def episodes(self) -> pd.DataFrame | None:
        path = self._download("episodes.csv")
        if path is None or not path.exists():
            return None
        table = pd.read_csv(path)
        table["episode_id"] = table["episode_id"].astype(str)
        return table

    @cached_property
    def trajectories(self) -> dict[str, dict] | None:
        path = self._download("trajectories.json")
        if path is None or not path.exists():
            return None
        return {str(k): v for k, v in json.loads(path.read_text()).items()}

    @cached_property
    def config(self) -> dict | None:
        path = self._download("config.yaml")
        if path is None or not path.exists():
            return None
        return yaml.safe_load(path.read_text())


def mix_weight_of(params: dict[str, str]) -> float | None:
    """The run's mixing weight: param `agent.mix_weight` (or any `*.mix_weight`)."""
    keys = [MIX_WEIGHT_PARAM] + sorted(k for k in params if k.endswith("mix_weight"))
    for key in keys:
        if key in params:
            try:
                value = float(params[key])
            except ValueError:
                continue
            if math.isfinite(value):
                return value
    return None


def same_value(a: Any, b: Any) -> bool:
    """Two parameter values are the same point (floats within 1e-9: a weight read back from a
    tag or a study)."""
    if isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        return abs(a - float(b)) <= 1e-9
    return a == b


def same_weight(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and same_value(float(a), b)


P = TypeVar("P")


def best_point(points: Sequence[P], score: Callable[[P], float], is_default: Callable[[P], bool],
               order: Callable[[P], Any]) -> P:
    """A sweep's best point, the one rule for the ablation's `best:` job and the report's chosen
    weight: the highest score; of the points tied at it, the one at the variant's default (its own
    job evaluates it on test), else the lowest by `order`. (Optuna's best_trial takes the first
    tied trial, and a grid's order is random.)"""
    top = max(score(p) for p in points)
    tied = [p for p in points if score(p) >= top - 1e-12]
    default = [p for p in tied if is_default(p)]
    return default[0] if default else min(tied, key=order)


@dataclass(frozen=True)
class Expected:
    """The eval identity rows (split test) and sweep points (split val) must have."""

    episodes: int
    max_steps: int
    val_episodes: int
    val_max_steps: int
    source: str

    def settings(self, split: str, mode: str) -> dict[str, Any]:
        """This identity as the config keys a run of `split` in `mode` was launched with."""
        test = split == "test"
        return {"eval.split": split, "eval.episodes": self.episodes if test else self.val_episodes,
                "eval.max_steps": self.max_steps if test else self.val_max_steps, "eval.mode": mode}


@dataclass
class SweepPoint:
    """One mixing weight of the sweep: its val trial runs, one per training seed."""

    weight: float
    runs: list[EvalRun]

    @property
    def mean_success(self) -> float:
        return sum(float(r.episodes["success"].mean()) for r in self.runs) / len(self.runs)


@dataclass
class Selection:
    """What the report shows: the runs (one per training seed) of every row, and the sweep."""

    experiment: str
    tracking_uri: str
    rows: dict[str, list[EvalRun]]
    world_key: str | None
    expected: Expected
    sweep_points: list[SweepPoint]
    chosen_weight: float | None  # the sweep's best val success
    chosen_test: list[EvalRun]  # the chosen weight's test runs (Ours' if it is the default)
    default_mix_weight: float | None
    notes: list[str]
    all_eval_runs: int

    @property
    def chosen(self) -> dict[str, EvalRun | None]:
        """The latest-started run of each row (the one trajectories and provenance name)."""
        return {k: (max(runs, key=lambda r: r.start_time) if runs else None)
                for k, runs in self.rows.items()}


def _check_store_exists(tracking_uri: str, experiment: str, populate_cmd: str) -> None:
    parsed = urlparse(tracking_uri)
    if parsed.scheme == "sqlite":
        path = Path(tracking_uri[len("sqlite:///"):])
        if not path.exists():
            raise ReportError(
                f"No MLflow store at {tracking_uri} ({path.resolve()} does not exist). "
                f"Populate experiment {experiment!r} first, e.g. `{populate_cmd}`, or point "
                "tracking.uri at the store the runs were logged to."
            )


def open_experiment(tracking_uri: str, experiment: str, profile: str) -> tuple[MlflowClient, str]:
    populate = f"python -m navllm.ablate profile={profile}"
    _check_store_exists(tracking_uri, experiment, populate)
    client = MlflowClient(tracking_uri=tracking_uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        names = [e.name for e in client.search_experiments(view_type=ViewType.ACTIVE_ONLY)]
        raise ReportError(
            f"No MLflow experiment {experiment!r} in {tracking_uri} (it has: "
            f"{', '.join(names) or 'none'}). Populate it with `{populate}` (every variant) or "
            f"`python -m navllm.run +variant=full profile={profile}` (one variant)."
        )
    return client, found.experiment_id


def search_eval_runs(client: MlflowClient, experiment_id: str) -> list[Run]:
    runs: list[Run] = []
    token = None
    while True:
        page = client.search_runs(
            [experiment_id], filter_string="tags.`navllm.stage` = 'eval'",
            run_view_type=ViewType.ACTIVE_ONLY, max_results=1000,
            order_by=["attributes.start_time DESC"], page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def machine_of(run: EvalRun) -> str | None:
    """`cpu (isa)` of the machine an eval run ran on (None for runs logged before the tags)."""
    cpu, isa = run.tags.get("navllm.machine.cpu"), run.tags.get("navllm.machine.isa")
    return f"{cpu} ({isa})" if cpu or isa else None


def one_per_seed(runs: list[EvalRun], notes: list[str], what: str) -> list[EvalRun]:
    """The latest run (by start time) with an episodes.csv of each training seed, by seed."""
    by_seed: dict[str, list[EvalRun]] = defaultdict(list)
    for r in sorted(runs, key=lambda r: r.start_time, reverse=True):
        by_seed[r.seed].append(r)
    picked = []
    for seed in sorted(by_seed, key=lambda s: (_as_int(s) is None, _as_int(s) or 0, s)):
        for r in by_seed[seed]:
            if r.episodes is not None:
                picked.append(r)
                break
            notes.append(f"Run {r.run_id} ({what}, seed {seed}) has no episodes.csv; skipped.")
    return picked


def is_earlier_round(run: EvalRun, expected: Expected) -> bool:
    """A test run on the first episodes only (`eval.episodes` < the rows'), as navllm.ablate's
    interim rounds leave them, at the rows' max_steps."""
    ident = run.identity
    episodes = _as_int(ident["episodes"]) if ident else None
    return ident is not None and ident["split"] == "test" and episodes is not None and \
        episodes < expected.episodes and _as_int(ident["max_steps"]) == int(expected.max_steps)


def _one_world(runs_by_what: dict[str, list[EvalRun]], split: str, tracking_uri: str) -> str | None:
    """The single world key these runs share, else a ReportError naming them and the fix."""
    worlds: dict[str, list[tuple[str, EvalRun]]] = defaultdict(list)
    for what, runs in runs_by_what.items():
        for r in runs:
            worlds[r.world_key].append((what, r))
    if len(worlds) <= 1:
        return next(iter(worlds), None)
    lines = [f"  world {key}: " + ", ".join(f"{r.run_id} ({what})" for what, r in found)
             for key, found in sorted(worlds.items(), key=lambda kv: str(kv[0]))]
    raise ReportError(
        f"The {split} eval runs the report would use are on {len(worlds)} different worlds "
        f"(tag `navllm.eval.world`), so their episodes are not the same episodes:\n"
        + "\n".join(lines)
        + f"\nFix: keep one world. Pin it with `report.world=<key>` (test rows), or delete the "
        f"stale runs (`MLFLOW_TRACKING_URI={tracking_uri} mlflow runs delete --run-id <id>`), or "
        "rerun the methods on the current world (`python -m navllm.ablate profile=...`)."
    )


def select_runs(
    tracking_uri: str, experiment: str, profile: str, expected: Expected,
    default_mix_weight: float | None, scratch: Path | None = None, world: str | None = None,
    rows: dict[str, Row] | None = None, composed: "ComposedKeys | None" = None,
) -> Selection:
    """The runs of every row and sweep point; `composed`: keep only the runs whose eval stage key
    is the composed config's (None: by eval identity alone)."""
    rows = ROWS if rows is None else rows
    client, experiment_id = open_experiment(tracking_uri, experiment, profile)
    scratch = Path(scratch or tempfile.mkdtemp(prefix="navllm-report-"))
    runs = [EvalRun(r, client, scratch) for r in search_eval_runs(client, experiment_id)]
    runs = [r for r in runs if r.tags.get("navllm.profile", profile) == profile]
    if not runs:
        raise ReportError(
            f"Experiment {experiment!r} in {tracking_uri} has no eval runs. Populate it with "
            f"`python -m navllm.ablate profile={profile}` or "
            f"`python -m navllm.run +variant=full profile={profile}`."
        )
    runs.sort(key=lambda r: r.start_time, reverse=True)
    finished = [r for r in runs if r.run.info.status == "FINISHED"]
    notes: list[str] = []
    untagged = [r for r in finished if r.identity is None]
    if untagged:
        notes.append(
            f"{len(untagged)} FINISHED eval run(s) have no eval-identity tags (`navllm.eval.split`, "
            "`.world`, `.episodes`, `.max_steps`, `.mode`: logged before they existed) and match no "
            "identity: ignored (" + ", ".join(f"{r.run_id[:8]} ({r.variant})" for r in untagged[:6])
            + (", ..." if len(untagged) > 6 else "") + ")."
        )
    tagged = [r for r in finished if r.identity is not None]

    candidates: dict[str, list[EvalRun]] = {}
    rounds = 0  # runs of an ablation's earlier rounds: one note for them all
    for key, row in rows.items():
        of_variant = [r for r in tagged if r.variant == row.variant and not r.is_sweep_trial]
        match = [r for r in of_variant
                 if r.matches("test", expected.episodes, expected.max_steps, row.mode)]
        if world is not None:
            match = [r for r in match if r.world_key == world]
        if row.variant == OURS and default_mix_weight is not None:
            other = [r for r in match if not same_weight(r.mix_weight, default_mix_weight)]
            match = [r for r in match if same_weight(r.mix_weight, default_mix_weight)]
            if other and key == OURS:
                notes.append(f"{len(other)} `full` test run(s) at other mixing weights than the default "
                             f"{default_mix_weight:g} are not Ours' row (the sweep's chosen weight may be one).")
        if composed is not None:
            match = composed.current(match, row.variant, expected.settings("test", row.mode), notes,
                                     f"`{row.variant}` ({row.mode})")
        elsewhere = [r for r in of_variant if r.identity["mode"] == row.mode
                     and not r.matches("test", expected.episodes, expected.max_steps, row.mode)]
        earlier = [r for r in elsewhere if is_earlier_round(r, expected)]
        rounds += len(earlier)
        elsewhere = [r for r in elsewhere if r not in earlier]
        if elsewhere:
            notes.append(f"`{row.variant}` ({row.mode}): {len(elsewhere)} run(s) at another eval "
                         f"identity ignored, e.g. {elsewhere[0].describe()}.")
        candidates[key] = match
    if rounds:
        notes.append(f"{rounds} test run(s) on the first episodes only (an ablation's earlier rounds, "
                     f"fewer than {expected.episodes}) are not rows.")
    for key, match in candidates.items():
        _one_world({key: match}, "test", tracking_uri)
    chosen_rows = {key: one_per_seed(match, notes, key) for key, match in candidates.items()}
    world_key = _one_world(chosen_rows, "test", tracking_uri)
    machines = sorted({machine_of(r) for runs in chosen_rows.values() for r in runs} - {None})
    if len(machines) > 1:
        notes.append(f"The rows' eval runs ran on {len(machines)} kinds of machine ({'; '.join(machines)}): "
                     "trained stages are bit-identical only on one kind (README, \"GPUs and clusters\"), so a "
                     "row rebuilt on another kind of machine can differ per episode.")

    # The mixing-weight sweep: val trials of `full`, one point per weight (the fine-tuning sweeps'
    # trials are `full` on val too, at the default weight, and are no points of this figure).
    mixing = [r for r in tagged if r.variant == OURS and r.is_sweep_trial and r.sweep_study().startswith(MIXING_SWEEP)]
    trials = [r for r in mixing if r.mix_weight is not None
              and r.matches("val", expected.val_episodes, expected.val_max_steps, "argmax")]
    off = [r for r in mixing if r not in trials]
    if composed is not None:  # a trial of the mixing sweep is `+variant=full eval.split=val model.mix_weight=w`
        trials = composed.current(trials, OURS, expected.settings("val", "argmax"), notes,
                                  "the mixing sweep's trials", weighted=True)
    if off:
        notes.append(f"{len(off)} sweep trial(s) at another eval identity ignored, e.g. {off[0].describe()}.")
    _one_world({"sweep trial": trials}, "val", tracking_uri)
    by_weight: dict[float, list[EvalRun]] = defaultdict(list)
    for r in trials:
        by_weight[round(r.mix_weight, 9)].append(r)
    points = [SweepPoint(w, picked) for w in sorted(by_weight)
              if (picked := one_per_seed(by_weight[w], notes, f"sweep trial w={w:g}"))]

    def test_runs_at(weight: float) -> list[EvalRun]:
        if same_weight(weight, default_mix_weight):
            return chosen_rows.get(OURS, [])
        at_weight = [r for r in tagged if r.variant == OURS and not r.is_sweep_trial
                     and same_weight(r.mix_weight, weight)
                     and r.matches("test", expected.episodes, expected.max_steps, "argmax")
                     and (world_key is None or r.world_key == world_key)]
        if composed is not None:
            at_weight = composed.current(at_weight, OURS, expected.settings("test", "argmax"), notes,
                                         f"`full` w={weight:g}", weighted=True)
        return one_per_seed(at_weight, notes, f"full w={weight:g}")

    # The chosen weight: the ablation's `best:` job's (`best_point`), so its test run is the one shown.
    chosen_weight, chosen_test = None, []
    if points:
        chosen_weight = best_point(points, lambda p: p.mean_success,
                                   lambda p: same_weight(p.weight, default_mix_weight), lambda p: p.weight).weight
        chosen_test = test_runs_at(chosen_weight)
    return Selection(experiment, tracking_uri, chosen_rows, world_key, expected, points,
                     chosen_weight, chosen_test, default_mix_weight, notes, len(runs))


def find_mix_weight(config: Any) -> float | None:
    """The first `mix_weight` in a (composed) config, shallowest first."""
    frontier = [config]
    while frontier:
        nxt = []
        for node in frontier:
            if isinstance(node, dict):
                value = node.get("mix_weight")
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    return float(value)
                nxt.extend(v for v in node.values() if isinstance(v, dict))
        frontier = nxt
    return None


def compose_config(args: Sequence[str]):
    """The config `python -m navllm.run ARGS` would run (a DictConfig)."""
    from hydra import compose
    from hydra.core.global_hydra import GlobalHydra

    from navllm.config import load_config

    if GlobalHydra.instance().is_initialized():  # inside `python -m navllm.report` (@hydra.main)
        return compose(config_name="config", overrides=list(args))
    return load_config(list(args))


def compose_full(profile: str, overrides: tuple[str, ...] = ()) -> dict:
    """The resolved config of `+variant=full profile=<profile>` (plus overrides), as a dict."""
    from omegaconf import OmegaConf

    return OmegaConf.to_container(compose_config(["+variant=full", f"profile={profile}", *overrides]), resolve=True)


class ComposedKeys:
    """Which eval runs are the composed config's: a run is when its eval stage key (tag
    `navllm.cache_key`) is the key that `+variant=<variant>` with the launch overrides, set to the
    run's eval identity, seed and weight, gives (navllm.pipeline.stage_keys: from the config
    alone, nothing is read). A run trained or evaluated under other settings has another key."""

    def __init__(self, launch_overrides: Sequence[str]):
        # the variant is the row's; Hydra's own settings (hydra/launcher=...) key no stage
        self.launch = [o for o in launch_overrides if not o.lstrip("+~").startswith(("variant=", "hydra"))]
        self._configs: dict[str, Any] = {}
        self._keys: dict[tuple, str | None] = {}
        self.failed: dict[str, str] = {}  # variant -> why its key could not be composed
        self._noted: set[str] = set()

    def key(self, variant: str, settings: dict[str, Any]) -> str | None:
        """The eval key of `variant` composed once, then `settings` ({dotted key: value}: leaf
        values, as a command line's `key=value` would set them) applied."""
        from omegaconf import OmegaConf

        from navllm.pipeline import stage_keys

        memo = (variant, *sorted(settings.items()))
        if memo in self._keys:
            return self._keys[memo]
        try:
            if variant not in self._configs:
                self._configs[variant] = compose_config([f"+variant={variant}", *self.launch])
            cfg = copy.deepcopy(self._configs[variant])  # a DictConfig's .copy() shares its nested nodes
            for dotted, value in settings.items():
                OmegaConf.update(cfg, dotted, value, merge=False)
            self._keys[memo] = stage_keys(cfg)["eval"]
        except Exception as exc:  # noqa: BLE001 - the report says so and takes the runs by identity
            self._keys[memo] = None
            self.failed.setdefault(variant, f"{type(exc).__name__}: {exc}")
        return self._keys[memo]

    def current(self, runs: list["EvalRun"], variant: str, settings: dict[str, Any] | Callable[["EvalRun"], dict],
                notes: list[str], what: str, weighted: bool = False) -> list["EvalRun"]:
        """The runs of `runs` whose eval key is the composed config's (at `settings`, or each
        run's own `settings(run)`, with its seed and, `weighted`, its mixing weight); a note for
        the others."""
        kept, other = [], []
        for r in runs:
            extra = {"seed": int(r.seed) if r.seed.isdigit() else r.seed}
            if weighted:
                extra["model.mix_weight"] = r.mix_weight
            want = self.key(variant, {**(settings(r) if callable(settings) else settings), **extra})
            (kept if want is None or r.tags.get("navllm.cache_key") == want else other).append(r)
        if variant in self.failed and variant not in self._noted:
            self._noted.add(variant)
            notes.append(f"The report cannot compose `+variant={variant}` to check which runs are the config's "
                         f"({self.failed[variant]}); its runs are taken by eval identity alone.")
        if other:
            notes.append(f"{what}: {len(other)} run(s) made under other settings than the config composed now "
                         f"(their eval stage key is not its key, e.g. {other[0].describe()}) are left out; rerun "
                         f"them with the current config (`python -m navllm.ablate`), or take every run of the "
                         f"eval identity with report.composed_runs_only=false.")
        return kept


def default_mix_weight(report_cfg: Any, profile: str) -> tuple[float | None, str]:
    """The mixing weight "Ours" is taken at, and where that came from."""
    configured = report_cfg.get("default_mix_weight") if report_cfg is not None else None
    if configured is not None:
        return float(configured), "set by report.default_mix_weight"
    try:
        weight = find_mix_weight(compose_full(profile))
        if weight is not None:
            return weight, f"the `mix_weight` of `+variant=full profile={profile}`"
    except Exception as exc:  # the full variant may not exist (yet): say so, don't fail
        log.info("could not compose +variant=full: %s", exc)
    return None, ("neither report.default_mix_weight nor a `mix_weight` in "
                  f"`+variant=full profile={profile}` gives one")


def expected_identity(report_cfg: Any, profile: str) -> Expected:
    """The eval identity of the profile's defaults: `eval.episodes` / `eval.max_steps` of the
    composed `+variant=full profile=<profile>` with `eval.split=test` (rows) and `eval.split=val`
    (sweep trials); `report.identity.*` overrides each (to report a non-default evaluation)."""
    given = dict((report_cfg or {}).get("identity") or {})
    found: dict[str, int] = {}
    sources = []
    for split, prefix in (("test", ""), ("val", "val_")):
        want = {k: given.get(prefix + k) for k in ("episodes", "max_steps")}
        if any(v is None for v in want.values()):
            try:
                ev = compose_full(profile, (f"eval.split={split}",))["eval"]
            except Exception as exc:
                raise ReportError(
                    f"Cannot compose `+variant=full profile={profile} eval.split={split}` to learn the "
                    f"profile's eval identity ({exc}); set report.identity.{prefix}episodes and "
                    f"report.identity.{prefix}max_steps instead.") from exc
            want = {k: (int(ev[k]) if want[k] is None else int(want[k])) for k in want}
            sources.append(f"`+variant=full profile={profile} eval.split={split}`")
        found[prefix + "episodes"], found[prefix + "max_steps"] = int(want["episodes"]), int(want["max_steps"])
    source = ("composed " + " and ".join(sources)) if sources else "set by report.identity"
    if sources and any(v is not None for v in given.values()):
        source += " (some values set by report.identity)"
    return Expected(**found, source=source)
