"""Hierarchical bootstrap intervals (homes, then episodes, then training seeds) and paired
differences on matched episodes.

The design has three sources of noise, nested: which homes were drawn, which episodes within
each home, and (when a method was trained with several seeds) which training seed. A naive
bootstrap over episodes treats the episodes of one home as independent draws and so gives
too narrow an interval when homes differ. Each resample here therefore

1. draws the homes (`scene_seed`) with replacement,
2. draws, within every drawn home, that home's episodes with replacement (a home drawn twice
   contributes two independent draws of its episodes),
3. draws the training seeds with replacement, independently per method.

Steps 1-2 become one weight matrix W (resamples x episodes: how often each episode is in a
resample). Drawing a home c times and its n episodes each time is one multinomial of c*n draws
over its n episodes, so W is a few vectorised multinomials, one per home. Step 3 is a count
matrix (resamples x seeds). A resampled mean is then a weighted sum, all in numpy.

Paired differences (method A minus method B) use the same W for both methods, built on the
episodes both played (matched on `episode_id`; the report only pairs runs that share one world
key, so an episode id names the same home, start and goal for both), and each method's own
seed draws. Identical methods give a zero-width interval at 0.

Everything is seeded: the same store gives the same report.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import pandas as pd

HOME = "scene_seed"
EPISODE = "episode_id"


@dataclass(frozen=True)
class Estimate:
    """A mean over episodes (and seeds) and its percentile-bootstrap interval."""

    mean: float
    low: float
    high: float
    n: int  # episodes
    seeds: int = 1
    homes: int = 0

    def contains(self, value: float) -> bool:
        return self.low - 1e-12 <= value <= self.high + 1e-12


NAN = Estimate(float("nan"), float("nan"), float("nan"), 0, 0, 0)


def _interval(stats: np.ndarray, point: float, confidence: float, n: int, seeds: int,
              homes: int) -> Estimate:
    alpha = (1.0 - confidence) / 2.0
    stats = stats[np.isfinite(stats)]
    if stats.size == 0 or not np.isfinite(point):
        return Estimate(point, float("nan"), float("nan"), n, seeds, homes)
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    # The percentile interval of a mean contains the sample mean except in pathological
    # (tiny, skewed) samples; widen to include it so the table never shows a contradiction.
    return Estimate(point, float(min(low, point)), float(max(high, point)), n, seeds, homes)


def bootstrap_mean(values, resamples: int = 2000, seed: int = 0,
                   confidence: float = 0.95) -> Estimate:
    """The naive bootstrap (episodes resampled as if independent): for comparison only."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return NAN
    idx = np.random.default_rng(seed).integers(0, x.size, size=(resamples, x.size))
    return _interval(x[idx].mean(axis=1), float(x.mean()), confidence, int(x.size), 1, 0)


class HierarchicalBootstrap:
    """Resampling plans, cached per episode set, shared by every method and metric of a report.

    `estimate` gives one method's mean and interval; `difference` a paired difference. Both take
    one episode table per training seed (columns episode_id, scene_seed and the metric)."""

    def __init__(self, resamples: int = 2000, seed: int = 0, confidence: float = 0.95):
        self.resamples, self.seed, self.confidence = int(resamples), int(seed), float(confidence)
        self._weights: dict[tuple, np.ndarray] = {}
        self._seed_draws: dict[tuple, np.ndarray] = {}
        self._frames: dict[int, tuple] = {}  # id(table) -> (table, indexed, positions, episode ids)

    # --- the episode tables, indexed once ------------------------------------------------

    def _frame(self, table: pd.DataFrame) -> tuple:
        entry = self._frames.get(id(table))
        if entry is None or entry[0] is not table:  # (the cache holds the table: ids stay unique)
            indexed = table.assign(**{EPISODE: table[EPISODE].astype(str)}).drop_duplicates(EPISODE)
            indexed = indexed.set_index(EPISODE)
            entry = (table, indexed, {}, frozenset(indexed.index.tolist()))
            self._frames[id(table)] = entry
        return entry

    def values(self, table: pd.DataFrame, ids: tuple, column: str) -> np.ndarray:
        """The column's values at these episode ids (nan where the table lacks one)."""
        _, indexed, positions, _ = self._frame(table)
        if ids not in positions:
            positions[ids] = indexed.index.get_indexer(list(ids))
        pos = positions[ids]
        out = indexed[column].to_numpy(dtype=float)[pos]
        out[pos < 0] = np.nan
        return out

    def shared_episodes(self, tables: list[pd.DataFrame]) -> tuple[tuple, tuple]:
        """(episode ids, their homes) that every table has, sorted by id. Without a scene_seed
        column every episode is its own home (the naive bootstrap)."""
        common = None
        for t in tables:
            ids = self._frame(t)[3]
            common = ids if common is None else common & ids
        ids = tuple(sorted(common or ()))
        if HOME not in tables[0]:
            return ids, ids
        indexed = self._frame(tables[0])[1]
        return ids, tuple(indexed[HOME].astype(str).to_numpy()[indexed.index.get_indexer(list(ids))])

    # --- the resampling plans ------------------------------------------------------------

    def episode_weights(self, episode_ids: tuple, homes: tuple) -> np.ndarray:
        """W (resamples x episodes): homes resampled, then episodes within each drawn home."""
        key = (episode_ids, homes)
        if key not in self._weights:
            rng = np.random.default_rng([self.seed, 0])
            home_ids, home_of = np.unique(np.asarray(homes), return_inverse=True)
            n_homes = len(home_ids)
            home_draws = rng.multinomial(n_homes, np.full(n_homes, 1.0 / n_homes), size=self.resamples)
            weights = np.zeros((self.resamples, len(episode_ids)))
            for h in range(n_homes):
                cols = np.flatnonzero(home_of == h)
                weights[:, cols] = rng.multinomial(home_draws[:, h] * len(cols),
                                                   np.full(len(cols), 1.0 / len(cols)))
            self._weights[key] = weights
        return self._weights[key]

    def seed_draws(self, n_seeds: int, stream: str) -> np.ndarray:
        """Counts (resamples x seeds) of each training seed in each resample; one stream per
        method so that two methods' seeds are drawn independently."""
        if n_seeds == 1:
            return np.ones((self.resamples, 1))
        key = (n_seeds, stream)
        if key not in self._seed_draws:
            rng = np.random.default_rng([self.seed, 1, zlib.crc32(stream.encode())])
            self._seed_draws[key] = rng.multinomial(n_seeds, np.full(n_seeds, 1.0 / n_seeds),
                                                    size=self.resamples).astype(float)
        return self._seed_draws[key]

    # --- the statistics --------------------------------------------------------------------

    def _resampled(self, tables: list[pd.DataFrame], ids: tuple, metric: str,
                   denominator: str | None, weights: np.ndarray, stream: str
                   ) -> tuple[float, np.ndarray]:
        """(point estimate, resampled estimates) of the mean of `metric`, or of the ratio
        sum(metric) / sum(denominator) when one is given (a rate per step, not per episode)."""
        num = np.stack([self.values(t, ids, metric) for t in tables])  # seeds x episodes
        draws = self.seed_draws(len(tables), stream)  # resamples x seeds
        # sum over seeds s and episodes e of draws[r, s] * weights[r, e] * num[s, e]: one
        # (resamples x episodes) @ (episodes x seeds) product, then the seed draws
        top = (draws * (weights @ num.T)).sum(axis=1)
        if denominator:
            den = np.stack([self.values(t, ids, denominator) for t in tables])
            bottom = (draws * (weights @ den.T)).sum(axis=1)
        else:  # a mean: the number of (seed, episode) draws
            den = np.ones_like(num)
            bottom = draws.sum(axis=1) * weights.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            stats = top / bottom
            if denominator:
                point = float(num.sum() / den.sum()) if den.sum() > 0 else float("nan")
            else:
                point = float(num.mean())  # every seed weighs the same
        return point, stats

    def estimate(self, tables: list[pd.DataFrame], metric: str, stream: str = "",
                 denominator: str | None = None) -> Estimate:
        """Mean of `metric` over the episodes every seed's table has, with its interval."""
        tables = [t for t in tables if metric in t and (denominator is None or denominator in t)]
        if not tables:
            return NAN
        ids, homes = self.shared_episodes(tables)
        if not ids:
            return NAN
        w = self.episode_weights(ids, homes)
        point, stats = self._resampled(tables, ids, metric, denominator, w, stream)
        return _interval(stats, point, self.confidence, len(ids), len(tables), len(set(homes)))

    def difference(self, tables_a: list[pd.DataFrame], tables_b: list[pd.DataFrame], metric: str,
                   stream_a: str = "a", stream_b: str = "b",
                   denominator: str | None = None) -> Estimate:
        """Paired A - B on the episodes both played: the same home and episode draws for both,
        each method's seeds drawn on its own stream."""
        def usable(tables):
            return [t for t in tables if metric in t and (denominator is None or denominator in t)]

        tables_a, tables_b = usable(tables_a), usable(tables_b)
        if not tables_a or not tables_b:
            return NAN
        ids, homes = self.shared_episodes(tables_a + tables_b)
        if not ids:
            return NAN
        w = self.episode_weights(ids, homes)
        point_a, a = self._resampled(tables_a, ids, metric, denominator, w, stream_a)
        point_b, b = self._resampled(tables_b, ids, metric, denominator, w, stream_b)
        seeds = max(len(tables_a), len(tables_b))
        return _interval(a - b, point_a - point_b, self.confidence, len(ids), seeds, len(set(homes)))


def hierarchical_mean(tables, metric: str, resamples: int = 2000, seed: int = 0,
                      confidence: float = 0.95) -> Estimate:
    """One method's mean and interval (a fresh plan: for one-off use and tests)."""
    return HierarchicalBootstrap(resamples, seed, confidence).estimate(_as_list(tables), metric)


def paired_difference(a, b, metric: str, resamples: int = 2000, seed: int = 0,
                      confidence: float = 0.95) -> Estimate:
    """Mean of (a - b) over matched episodes with a paired hierarchical-bootstrap interval."""
    return HierarchicalBootstrap(resamples, seed, confidence).difference(_as_list(a), _as_list(b), metric)


def _as_list(tables) -> list[pd.DataFrame]:
    return [tables] if isinstance(tables, pd.DataFrame) else list(tables)
