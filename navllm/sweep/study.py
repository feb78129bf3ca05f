"""Optuna plumbing shared by the sweeper (hydra_plugins.navllm_optuna_sweeper) and the job.

- `resolve_storage(url, study_name, launch_dir)`: the default storage is
  `sqlite:///<launch_dir>/<study_name>.optuna.db`; relative sqlite paths are made absolute
  so jobs running elsewhere (joblib workers, SLURM nodes sharing the filesystem) open the
  same file.
- `study_lock(url, study_name)`: a lock shared by every process that uses the study:
  `pg_advisory_lock` on PostgreSQL, `GET_LOCK` on MySQL, `navllm.locks.file_lock` on a
  `<db>.lock` file beside a sqlite database. The sweeper holds it while it counts the study's trials and
  creates the next one, which makes `n_trials` exact with any number of workers.
- `make_sampler(spec, trial_number)`, `make_pruner(spec)`: from the sweeper's config.
- `counted_trials(trials)`: how many of a study's trials count towards `n_trials`.
- `trial_config(cfg, searched, ignored)`, `config_mismatch(study, config)`: what every trial of a
  study shares (the job config but the searched keys), recorded on the study, so a study made
  under other defaults is refused, not taken for this config's.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import os
import threading
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import optuna

from navllm.config_values import flatten
from navllm.locks import file_lock

log = logging.getLogger(__name__)

SAMPLERS = ("tpe", "random", "grid", "qmc")
# A trial cut short because its sweeper stopped (Ctrl-C, SIGTERM, a launcher error, a
# killed sweeper found later) is FAIL with this user attr, and does not count towards
# n_trials: relaunching the sweep replaces it.
INTERRUPTED = "navllm.interrupted"
PRUNERS = ("median", "percentile", "none")


TRIAL_CONFIG = "navllm.trial_config"  # the study user attr that holds it


def trial_config(cfg: Any, searched: Sequence[str], ignored: Sequence[str]) -> dict:
    """What a study's trials share: the composed job config without `hydra`, the searched keys
    and the `ignored` ones, interpolations as written (`${...}`: their targets are in it)."""
    from omegaconf import OmegaConf

    plain = OmegaConf.to_container(cfg, resolve=False) if not isinstance(cfg, dict) else copy.deepcopy(cfg)
    for dotted in ("hydra", *ignored, *searched):
        *parents, leaf = dotted.split(".")
        node = plain
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return plain


def config_mismatch(study: optuna.Study, config: dict) -> str | None:
    """None when `study` was made for `config` (a `trial_config`) or records none (a study of
    an older navllm: it is taken as this config's); else the differing keys, a few of them."""
    import json

    recorded = study.user_attrs.get(TRIAL_CONFIG)
    if recorded is None:
        return None
    old, new = flatten(json.loads(recorded)), flatten(json.loads(json.dumps(config, default=str)))
    keys = sorted(k for k in old.keys() | new.keys() if old.get(k, "<absent>") != new.get(k, "<absent>"))
    if not keys:
        return None
    shown = [f"{k}: {old.get(k, '<absent>')!r} -> {new.get(k, '<absent>')!r}" for k in keys[:4]]
    more = f" and {len(keys) - 4} more" if len(keys) > 4 else ""
    return "; ".join(shown) + more


def mismatch_message(study_name: str, storage_url: str, mismatch: str) -> str:
    path = sqlite_path(storage_url)
    aside = (f"move its file aside (mv {path} {path}.old: nothing in it is lost)" if path not in (None, ":memory:")
             else f"delete it (optuna delete-study --study-name {study_name} --storage URL)")
    return (f"study {study_name!r} in {redact(storage_url)} holds the trials of another config ({mismatch}), "
            f"so none of them is this config's. Fix: {aside} and relaunch, or name a new study: "
            f"hydra.sweeper.study_name={study_name}-2")


def record_config(study: optuna.Study, config: dict) -> None:
    """Record `config` on a study that records none yet (a new one, or one of an older navllm)."""
    import json

    if TRIAL_CONFIG in study.user_attrs:
        return
    if study.get_trials(deepcopy=False):
        log.warning("study %s records no config (an older navllm made it): its %d trials are taken as "
                    "this config's; if its defaults changed since, move its storage aside",
                    study.study_name, len(study.get_trials(deepcopy=False)))
    study.set_user_attr(TRIAL_CONFIG, json.dumps(config, sort_keys=True, default=str))


def resolve_storage(url: str | None, study_name: str, launch_dir: str | os.PathLike) -> str:
    """The SQLAlchemy URL of the study's storage, with sqlite paths made absolute."""
    if not url:
        return f"sqlite:///{Path(launch_dir, f'{study_name}.optuna.db').resolve()}"
    path = sqlite_path(url)
    if path is not None and path != ":memory:" and not os.path.isabs(path):
        return f"sqlite:///{Path(launch_dir, path).resolve()}"
    return url


def sqlite_path(url: str) -> str | None:
    """The file path of a `sqlite:///...` URL (None for other databases)."""
    if not url.startswith("sqlite:"):
        return None
    rest = url[len("sqlite:"):]
    if not rest.startswith("///"):
        return ":memory:" if rest in ("", "//") else rest.lstrip("/")
    return rest[3:] or ":memory:"


def redact(url: str) -> str:
    """The URL with any password replaced by ***, for logs and MLflow tags."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a SQLAlchemy URL (e.g. an http tracking server): leave as is
        return url


def _lock_key(study_name: str) -> int:
    digest = hashlib.sha256(f"navllm.optuna:{study_name}".encode()).digest()
    return int.from_bytes(digest[:8], "big", signed=True)


_thread_locks: dict[str, threading.Lock] = {}


@contextlib.contextmanager
def study_lock(url: str, study_name: str) -> Iterator[None]:
    """Mutual exclusion among every process working on `study_name` in storage `url`."""
    path = sqlite_path(url)
    if path is not None and path != ":memory:":
        with file_lock(path + ".lock"):
            yield
        return
    if url.startswith(("postgresql", "mysql", "mariadb")):
        import sqlalchemy as sa
        from sqlalchemy.pool import NullPool

        engine = sa.create_engine(url, poolclass=NullPool)
        try:
            with engine.connect() as conn:
                if url.startswith("postgresql"):
                    key = _lock_key(study_name)
                    conn.execute(sa.text("SELECT pg_advisory_lock(:k)"), {"k": key})
                    conn.commit()
                    try:
                        yield
                    finally:
                        conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": key})
                        conn.commit()
                else:
                    name = f"navllm.optuna.{_lock_key(study_name)}"
                    conn.execute(sa.text("SELECT GET_LOCK(:n, -1)"), {"n": name})
                    try:
                        yield
                    finally:
                        conn.execute(sa.text("SELECT RELEASE_LOCK(:n)"), {"n": name})
        finally:
            engine.dispose()
        return
    log.warning(
        "storage %s has no cross-process lock: n_trials is exact only within this process",
        redact(url),
    )
    with _thread_locks.setdefault(f"{url}|{study_name}", threading.Lock()):
        yield


def counted_trials(trials: Sequence[optuna.trial.FrozenTrial]) -> int:
    """Trials that count towards n_trials: RUNNING, COMPLETE, PRUNED, and FAIL unless the trial
    was interrupted by its sweeper stopping (enqueued WAITING points do not count)."""
    TrialState = optuna.trial.TrialState
    return sum(t.state in (TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED)
               or (t.state == TrialState.FAIL and not t.user_attrs.get(INTERRUPTED)) for t in trials)


def pick_objective(value: Any, objective: str) -> float:
    """The objective from what a job returned or reported: a number, or a mapping of
    metrics holding `objective` (a dotted path into nested mappings is allowed)."""
    found = value
    if isinstance(found, Mapping) or hasattr(found, "items"):
        for part in objective.split("."):
            if not (isinstance(found, Mapping) or hasattr(found, "items")) or part not in found:
                keys = sorted(value.keys()) if hasattr(value, "keys") else []
                raise ValueError(
                    f"the job returned a mapping without the objective {objective!r} "
                    f"(keys: {keys}); return a number or a mapping holding it"
                )
            found = found[part]
    if isinstance(found, bool) or not isinstance(found, (int, float)):
        try:
            import numpy as np

            if isinstance(found, np.generic) and np.issubdtype(found.dtype, np.number):
                return float(found)
        except ImportError:  # pragma: no cover
            pass
        raise ValueError(
            f"the job returned {type(value).__name__} {value!r}; the sweep needs a number "
            f"(the objective {objective!r}) or a mapping of metrics holding it"
        )
    return float(found)


def make_sampler(spec: Mapping[str, Any], trial_number: int | None = None, dims: Sequence = ()):
    """An Optuna sampler from `hydra.sweeper.sampler`.

    - `tpe`, `random`: with a seed, each trial gets its own generator seeded from (seed, trial
      number): a sweep is reproducible from its history, and two workers sharing a study do
      not draw the same values.
    - `grid`: every combination of `points` values per numeric parameter (evenly spread over
      its range, log-spread for log_*) and every choice, in a seeded order: it covers the whole
      range, which a few TPE start-up draws do not.
    - `qmc`: a scrambled Sobol sequence (Optuna's QMCSampler), seeded once for the study.
    """
    name = str(spec.get("name", "tpe")).lower()
    seed = spec.get("seed")
    if name == "grid":
        return SweeperGridSampler(grid_space(dims, int(spec.get("points", 6))), seed=seed)
    if name == "qmc":
        return optuna.samplers.QMCSampler(qmc_type="sobol", scramble=True, seed=seed)
    if seed is not None and trial_number is not None:
        seed = (int(seed) * 1_000_003 + int(trial_number)) % (2**32)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "tpe":
        return optuna.samplers.TPESampler(
            seed=seed,
            n_startup_trials=int(spec.get("n_startup_trials", 10)),
            multivariate=bool(spec.get("multivariate", False)),
            constant_liar=bool(spec.get("constant_liar", False)),
        )
    raise ValueError(
        f"hydra.sweeper.sampler.name={name!r} is not supported; use one of {', '.join(SAMPLERS)}"
    )


class SweeperGridSampler(optuna.samplers.GridSampler):
    """GridSampler without its `study.stop()` once the grid is done: that works only inside
    `study.optimize`, and the sweeper stops at n_trials itself (past the grid's size, points
    repeat)."""

    def after_trial(self, study, trial, state, values) -> None:
        return None


def grid_space(dims: Sequence, points: int) -> dict[str, list]:
    """GridSampler's search space: `points` values per numeric parameter, every choice."""
    import numpy as np

    if points < 2:
        raise ValueError(f"hydra.sweeper.sampler.points={points}: a grid needs at least 2 points per parameter")
    space: dict[str, list] = {}
    for d in dims:
        if d.kind == "choice":
            space[d.name] = list(d.choices)
            continue
        spread = np.geomspace if d.kind.startswith("log") else np.linspace
        values = np.round(spread(float(d.low), float(d.high), points), 12)  # 0.6, not 0.6000000000000001
        if d.step is not None:  # onto the parameter's own grid
            values = float(d.low) + np.round((values - float(d.low)) / float(d.step)) * float(d.step)
        if d.kind in ("int", "log_int"):
            values = np.round(values).astype(int)
        space[d.name] = sorted({v.item() for v in values})
    return space


def make_pruner(spec: Mapping[str, Any] | None):
    """An Optuna pruner from `hydra.sweeper.pruner` (also rebuilt in the job)."""
    spec = spec or {}
    name = str(spec.get("name", "none")).lower()
    if name == "none":
        return optuna.pruners.NopPruner()
    common = dict(
        n_startup_trials=int(spec.get("n_startup_trials", 5)),
        n_warmup_steps=int(spec.get("n_warmup_steps", 0)),
        interval_steps=int(spec.get("interval_steps", 1)),
        n_min_trials=int(spec.get("n_min_trials", 1)),
    )
    if name == "median":
        return optuna.pruners.MedianPruner(**common)
    if name == "percentile":
        return optuna.pruners.PercentilePruner(float(spec.get("percentile", 25.0)), **common)
    raise ValueError(
        f"hydra.sweeper.pruner.name={name!r} is not supported; use one of {', '.join(PRUNERS)}"
    )
