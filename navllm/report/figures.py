"""The report's figures, drawn from eval runs' artifacts only (nothing is re-evaluated).

- `mix_weight.png`: success and SoftSPL against the mixing weight (val sweep trials, one point
  per weight, the chosen weight's test run beside).
- `category_success.png`: success by goal category for every method that ran.
- `trajectories_<variant>.png`: Ours beside a variant on the same home, start and goal.

Each function returns a `Figure` (file name + caption) or raises `Skipped` with the reason,
which report.md prints in the figure's place.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from navllm.report.paper import METHODS, OURS, PAPER_MIX_WEIGHT  # noqa: E402
from navllm.report.stats import Estimate, HierarchicalBootstrap  # noqa: E402
from navllm.report.store import EvalRun, SweepPoint  # noqa: E402
from navllm.report.tables import MethodResult, category_names  # noqa: E402

log = logging.getLogger(__name__)
DPI = 130


class Skipped(Exception):
    """A figure that cannot be drawn from the store; the message says why."""


@dataclass
class Figure:
    file: str  # relative to the report directory
    title: str
    caption: str


def _yerr(estimates: list[Estimate]) -> np.ndarray:
    return np.array([[e.mean - e.low for e in estimates], [e.high - e.mean for e in estimates]])


def _save(fig, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


# --- success and SoftSPL against the mixing weight --------------------------------------


def mix_weight_figure(points: list[SweepPoint], chosen_weight: float | None,
                      chosen_test: list[EvalRun], il: MethodResult | None, out_dir: Path,
                      profile: str, boot: HierarchicalBootstrap) -> Figure:
    """Success and SoftSPL against w: the val sweep trials (hierarchical-bootstrap intervals),
    the chosen weight and the paper's 0.8 marked, and the chosen weight's test result."""
    if len(points) < 2:
        raise Skipped(
            f"needs val sweep trials of `full` at two or more mixing weights, found {len(points)}; run "
            f"the sweep: `python -m navllm.run -m +sweep=mixing_weight profile={profile}`"
        )
    weights = np.array([p.weight for p in points])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
    for ax, metric, label in zip(axes, ("success", "soft_spl"), ("Success", "SoftSPL")):
        est = [boot.estimate([r.episodes for r in p.runs], metric, stream=f"w={p.weight:g}")
               for p in points]
        means = np.array([e.mean for e in est])
        ax.plot(weights, means, color="tab:blue", alpha=0.5, zorder=1)
        ax.errorbar(weights, means, yerr=_yerr(est), fmt="o", color="tab:blue", capsize=4,
                    label="val (sweep trials)", zorder=2)
        top = max(e.high for e in est)
        if chosen_weight is not None:
            ax.axvline(chosen_weight, color="tab:green", ls="-", alpha=0.6,
                       label=f"chosen w = {chosen_weight:g} (best val success)")
            if chosen_test:
                test = boot.estimate([r.episodes for r in chosen_test], metric,
                                     stream=f"test w={chosen_weight:g}")
                ax.errorbar([chosen_weight], [test.mean], yerr=_yerr([test]), fmt="*", ms=11,
                            color="tab:green", capsize=4, label="test, chosen w", zorder=3)
                top = max(top, test.high)
        ax.axvline(PAPER_MIX_WEIGHT, color="tab:red", ls=":", label=f"paper's w = {PAPER_MIX_WEIGHT:g}")
        if il is not None and il.ran and metric in il.est:
            ax.axhline(il.est[metric].mean, color="gray", ls="--", label=f"IL ({il.mode}, test)")
            top = max(top, il.est[metric].mean)
        ax.set_ylim(-0.02, min(1.02, max(0.1, 1.15 * top)))  # rates live in [0, 1]
        ax.set_xlim(-0.05, 1.05)
        ax.set_xlabel("mixing weight w (agent.mix_weight)")
        ax.set_ylabel(f"{label} (mean over episodes)")
        ax.set_title(f"{label} vs mixing weight")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    n = min(len(r.episodes) for p in points for r in p.runs)
    fig.suptitle(f"Mixing-weight sweep of Ours on val (profile {profile}; ≥{n} episodes per point, "
                 f"{boot.confidence * 100:g}% hierarchical-bootstrap CI)", fontsize=11)
    fig.tight_layout()
    _save(fig, out_dir / "figures" / "mix_weight.png")
    test_runs = ", ".join(f"`{r.run_id[:8]}`" for r in chosen_test) or "none"
    return Figure(
        "figures/mix_weight.png", "Success and SoftSPL against the mixing weight",
        f"{len(points)} weights from the val sweep trials, each point the trials at that weight (the "
        f"latest per training seed); error bars: {boot.confidence * 100:g}% hierarchical bootstrap "
        f"(homes, episodes, seeds). Green: the chosen weight (best val success) and its test run(s) "
        f"({test_runs}); red: the paper's {PAPER_MIX_WEIGHT:g}. Runs: "
        + ", ".join(f"{p.weight:g} → " + "/".join(f"`{r.run_id[:8]}`" for r in p.runs) for p in points) + ".",
    )


# --- success by goal category -------------------------------------------------------------


def category_figure(results: dict[str, MethodResult], out_dir: Path, profile: str,
                    confidence: float = 0.95) -> Figure:
    ran = [r for r in results.values() if r.ran and r.categories]
    cats = category_names(results)
    if not ran or not cats:
        raise Skipped("no eval run with per-episode goal categories")
    width = 0.8 / len(ran)
    x = np.arange(len(cats))
    fig, ax = plt.subplots(figsize=(max(7, 1.3 * len(cats) + 0.4 * len(ran)), 4.2))
    colors = plt.get_cmap("tab10")
    for i, res in enumerate(ran):
        est = [res.categories.get(c, Estimate(np.nan, np.nan, np.nan, 0)) for c in cats]
        means = np.array([e.mean for e in est])
        err = np.nan_to_num(_yerr(est))
        ax.bar(x + (i - (len(ran) - 1) / 2) * width, np.nan_to_num(means), width, yerr=err,
               capsize=2, color=colors(i % 10), error_kw=dict(ecolor="0.3", lw=1), label=f"{res.row.label} ({res.mode})",
               edgecolor="black" if res.variant == OURS else None, linewidth=1.2)
    counts = {c: max((r.categories[c].n for r in ran if c in r.categories), default=0) for c in cats}
    ax.set_xticks(x, [f"{c}\n(n={counts[c]})" for c in cats])
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("goal category (episodes per category)")
    ax.set_ylabel("Success (test)")
    ax.set_title(f"Success by goal category (profile {profile}; {confidence * 100:g}% bootstrap CI)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(len(ran), 5), loc="upper center", bbox_to_anchor=(0.5, -0.2))
    _save(fig, out_dir / "figures" / "category_success.png")
    return Figure("figures/category_success.png", "Success by goal category",
                  "Mean success per goal category for every method with an eval run; error bars: "
                  f"{confidence * 100:g}% hierarchical bootstrap over that category's episodes.")


# --- trajectories on the top-down map ----------------------------------------------------


def pick_episode(a: EvalRun, b: EvalRun, prefer: str) -> tuple[str, str]:
    """A shared episode where the two runs differ most; returns (episode_id, why)."""
    ta, tb = a.episodes.set_index("episode_id"), b.episodes.set_index("episode_id")
    trajs_a, trajs_b = a.trajectories or {}, b.trajectories or {}
    shared = sorted(set(ta.index) & set(tb.index) & set(trajs_a) & set(trajs_b))
    if not shared:
        raise Skipped(f"runs {a.run_id[:8]} and {b.run_id[:8]} share no episode with a trajectory")

    def gap(eid: str, col: str) -> float:
        return abs(float(ta.at[eid, col]) - float(tb.at[eid, col])) if col in ta and col in tb else 0.0

    if prefer == "collisions":
        order = ("collisions", "success", "soft_spl")
    else:
        order = ("success", "soft_spl", "collisions")
    best = max(shared, key=lambda e: tuple(gap(e, c) for c in order))  # ties: the first id
    why = ", ".join(f"|Δ {c}| = {gap(best, c):.3g}" for c in order)
    return best, f"the shared episode where they differ most in {order[0]} (then {order[1]}): {why}"


def _load_map(run: EvalRun, scene_seed: int):
    """(home, grid) regenerated from the run's resolved sim config, or (None, None)."""
    sim = (run.config or {}).get("sim")
    if not sim:
        return None, None, "the run has no config.yaml with a sim section"
    try:
        from navllm.sim.home import generate_home
        from navllm.sim.navgrid import NavGrid

        home = generate_home(int(scene_seed), sim["home"])
        grid = NavGrid(home, float(sim["cell_size"]), float(sim["agent_radius"]),
                       float(sim.get("view_point_radius", 1.0)))
        return home, grid, ""
    except Exception as exc:  # the world code changed or is missing: draw paths without a map
        log.warning("cannot regenerate home %s: %s", scene_seed, exc)
        return None, None, f"home {scene_seed} could not be regenerated ({exc})"


def _goal_id(goal) -> int | None:
    from navllm.sim.categories import CATEGORY_IDS

    if isinstance(goal, str):
        return CATEGORY_IDS.get(goal)
    try:
        return int(goal)
    except (TypeError, ValueError):
        return None


def _fallback_map(ax, home, grid, goal: int | None) -> None:
    """Walls and furniture boxes, for when navllm.sim.topdown cannot draw the map."""
    ax.imshow(grid.navigable, origin="lower", extent=grid.extent, interpolation="nearest",
              cmap=ListedColormap(["#d0d0d0", "white"]), vmin=0, vmax=1)  # grey: not navigable
    for wall in home.walls:
        x0, y0, x1, y1 = wall.bounds
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="dimgray"))
    for obj in home.objects:
        x0, y0, x1, y1 = obj.footprint
        is_goal = goal is not None and obj.category == goal
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="gold" if is_goal else "tan",
                               ec="darkorange" if is_goal else "sienna", lw=1.5 if is_goal else 0.5))


def _draw_episode(ax, home, grid, goal: int | None, traj: dict, color: str) -> None:
    """The map (navllm.sim.topdown.render_topdown) with this run's path, collisions and start."""
    path = np.asarray(traj.get("path") or [], dtype=float).reshape(-1, 2)
    hits = np.asarray(traj.get("collision_points") or [], dtype=float).reshape(-1, 2)
    start = tuple(path[0]) if len(path) else None
    drawn = False
    if home is not None:
        try:
            from navllm.sim.topdown import render_topdown

            render_topdown(home, grid, path=path, collisions=hits, goal_category=goal, start=start,
                           ax=ax, path_color=color)
            drawn = True
        except (ImportError, TypeError) as exc:  # missing or another signature: draw it here
            log.warning("render_topdown unavailable (%s); drawing the map directly", exc)
            _fallback_map(ax, home, grid, goal)
    if not drawn:
        if len(path):
            ax.plot(path[:, 0], path[:, 1], "-", color=color, lw=1.5, zorder=5)
            ax.plot(*path[-1], "s", color=color, ms=5, zorder=6)
        if len(hits):
            ax.plot(hits[:, 0], hits[:, 1], "x", color="red", ms=5, mew=1.5, zorder=7)
        if start is not None:
            ax.plot(*start, "o", color="k", ms=6, zorder=8)
    handles = [Line2D([], [], color=color, lw=1.5, label="path"),
               Line2D([], [], color="k", marker="o", ls="", label="start"),
               Line2D([], [], color=color, marker="s", ls="", label="end"),
               Line2D([], [], color="red", marker="x", mew=1.5, ls="", label=f"collision ({len(hits)})")]
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=4,
              frameon=False)


def trajectory_figure(ours: EvalRun | None, other: EvalRun | None, other_variant: str,
                      prefer: str, out_dir: Path, profile: str) -> Figure:
    missing = [v for v, r in ((OURS, ours), (other_variant, other)) if r is None]
    if missing:
        cmds = "; ".join(f"`python -m navllm.run +variant={v} profile={profile}`" for v in missing)
        raise Skipped(f"no eval run of {', '.join(missing)} ({cmds})")
    if ours.trajectories is None or other.trajectories is None:
        raise Skipped("an eval run lacks its trajectories.json artifact")
    eid, why = pick_episode(ours, other, prefer)
    row = ours.episodes.set_index("episode_id").loc[eid]
    goal_name = str(row.get("goal_category", "?"))
    home, grid, map_note = _load_map(ours, int(row["scene_seed"]))

    aspect = 1.0
    if home is not None:
        x0, y0, x1, y1 = home.bounds
        aspect = min(max((y1 - y0) / max(x1 - x0, 1e-6), 0.3), 2.0)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5 * aspect + 1.4), sharex=True, sharey=True)
    for ax, run, variant, color in ((axes[0], ours, OURS, "tab:blue"),
                                    (axes[1], other, other_variant, "tab:purple")):
        _draw_episode(ax, home, grid, _goal_id(goal_name), run.trajectories[eid], color)
        r = run.episodes.set_index("episode_id").loc[eid]
        outcome = "success" if float(r["success"]) > 0.5 else "failure"
        ax.set_title(f"{METHODS[variant].label}: {outcome}, SoftSPL {float(r['soft_spl']):.2f}, "
                     f"{int(r['collisions'])} collisions, {int(r['steps'])} steps", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (m)")
    fig.suptitle(f"{METHODS[OURS].label} vs {METHODS[other_variant].label}: episode {eid} "
                 f"(home {int(row['scene_seed'])}, goal: {goal_name})", fontsize=11)
    fig.tight_layout()
    name = f"figures/trajectories_{other_variant}.png"
    _save(fig, out_dir / name)
    caption = (f"Same home, start and goal for both: episode `{eid}`, {why}. Runs `{ours.run_id[:8]}` "
               f"(Ours) and `{other.run_id[:8]}` ({other_variant}); black dot: start, square: where "
               "the episode ended, red crosses: colliding steps, shaded: the goal's view points.")
    if map_note:
        caption += f" No map drawn: {map_note}."
    return Figure(name, f"Trajectories: Ours vs {METHODS[other_variant].label}", caption)




# --- the RL baselines' learning curves ----------------------------------------------------

RL_TRAIN_STAGES = {"rl": "train_rl", "rl_ft": "train_rl_ft"}  # baseline -> its training stage


def learning_curve_figure(chosen: dict[str, EvalRun | None], out_dir: Path, profile: str) -> Figure:
    """Training success and episode return (means over the last `stats_window` finished episodes,
    logged per PPO update as train/success, train/episode_return) against env frames
    (train/frames), one line per RL baseline, from the eval run's upstream training run."""
    curves = {}
    for variant, stage in RL_TRAIN_STAGES.items():
        run = chosen.get(variant)
        train_id = run.upstream.get(stage) if run is not None else None
        if train_id is None:
            continue
        history = {key: {m.step: m.value for m in run.client.get_metric_history(train_id, f"train/{key}")}
                   for key in ("frames", "success", "episode_return")}
        steps = sorted(set(history["frames"]) & set(history["success"]))
        if steps:
            curves[variant] = (train_id, {k: np.array([h.get(s, np.nan) for s in steps]) for k, h in history.items()})
    if not curves:
        raise Skipped("no eval run of rl or rl_ft with a training run that logged train/frames "
                      f"(`python -m navllm.run +variant=rl profile={profile}`)")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for variant, (_, c) in curves.items():
        label = METHODS[variant].label if variant in METHODS else variant
        axes[0].plot(c["frames"], c["success"], marker=".", label=label)
        axes[1].plot(c["frames"], c["episode_return"], marker=".", label=label)
    axes[0].set_ylabel("training success")
    axes[1].set_ylabel("training episode return")
    for ax in axes:
        ax.set_xlabel("env frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    name = "figures/learning_curves.png"
    _save(fig, out_dir / name)
    frames = ", ".join(f"{METHODS[v].label if v in METHODS else v}: {int(c['frames'][-1]):,} frames "
                       f"(run `{rid[:8]}`)" for v, (rid, c) in curves.items())
    caption = ("Per PPO update, the mean success and return of the last finished training episodes "
               f"(sampled actions, training homes). Frames trained: {frames}. The paper's DD-PPO and "
               "RL-FT baselines trained on hundreds of millions of frames.")
    return Figure(name, "Learning curves of the RL baselines", caption)


# --- fine-tuning: the held-out learning curve and the data-scale study --------------------

HELDOUT_RATES = ("accuracy", "stop_recall", "stop_precision", "follow_rate", "blocked_forward_rate")
FINETUNE_STAGE = "finetune"  # the eval run's upstream tag naming its fine-tuning run


def heldout_curve_figure(run: EvalRun | None, variant: str, out_dir: Path, profile: str) -> Figure:
    """The fine-tuning run's held-out teacher-forced scores (heldout/*, navllm.training.heldout)
    against the pairs seen, for one fine-tuned variant's chosen eval run."""
    train_id = run.upstream.get(FINETUNE_STAGE) if run is not None else None
    if train_id is None:
        raise Skipped(f"no test eval run of {variant} with a fine-tuning run "
                      f"(`python -m navllm.run +variant={variant} profile={profile}`)")
    history = {key: sorted((m.step, m.value) for m in run.client.get_metric_history(train_id, f"heldout/{key}"))
               for key in ("nll",) + HELDOUT_RATES}
    if not history["nll"]:
        raise Skipped(f"{variant}'s fine-tuning run {train_id[:8]} logged no heldout/nll (it ran with "
                      "training.finetune.heldout_every=0, or before the held-out curve existed)")
    label = METHODS[variant].label if variant in METHODS else variant
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    steps, values = zip(*history["nll"])
    left.plot(steps, values, marker=".", color="black")
    left.set_ylabel("answer NLL per token (val demos)")
    for key in HELDOUT_RATES:
        if history[key]:
            s, v = zip(*history[key])
            right.plot(s, v, marker=".", label=key.replace("_", " "))
    right.set_ylabel("share of val demo steps")
    right.set_ylim(-0.02, 1.02)
    right.legend(fontsize=7)
    for ax in (left, right):
        ax.set_xlabel("training pairs seen")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{label}: teacher-forced on the val homes' demonstrations", fontsize=10)
    fig.tight_layout()
    name = f"figures/heldout_{variant}.png"
    _save(fig, out_dir / name)
    final = ", ".join(f"{k.replace('_', ' ')} {history[k][-1][1]:.3f}" for k in ("nll",) + HELDOUT_RATES
                      if history[k])
    params = run.client.get_run(train_id).data.params
    budget = (f"{params['pairs_per_epoch']} pairs per epoch, {params['epochs']} epochs, {params['iterations']} "
              "iterations" if "pairs_per_epoch" in params else "budget not logged")
    caption = (f"{label}'s fine-tuning run `{train_id[:8]}` ({budget}), scored every "
               "`training.finetune.heldout_every` iterations on demonstrations in the val homes, teacher-forced "
               "(the demonstrator's observations and history; the model acts as in evaluation): accuracy = the "
               "demonstrated action, follow rate = the collector's most likely action, blocked forward = move "
               "forward where the collision check zeroes it. Ground truth scores here, it never feeds an "
               f"evaluated agent. Last point: {final}.")
    return Figure(name, f"Held-out learning curve: {label}", caption)


def finetune_data_figure(points: list[tuple[int, EvalRun]], il_val: EvalRun | None, out_dir: Path,
                         profile: str, boot: HierarchicalBootstrap) -> Figure:
    """Val success and SoftSPL of `full` against its fine-tuning pairs (the finetune_data sweep's
    trials: (pairs per epoch, val eval run)), with intervals; IL's val figure as a reference line."""
    if len(points) < 2:
        raise Skipped(f"needs val trials of the finetune_data sweep at two or more data sizes, found "
                      f"{len(points)}; run `python -m navllm.run -m +sweep=finetune_data profile={profile}`")
    points = sorted(points, key=lambda p: p[0])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    numbers = []
    for ax, metric, label in ((axes[0], "success", "Success"), (axes[1], "soft_spl", "SoftSPL")):
        est = [boot.estimate([r.episodes], metric, stream=f"data {pairs}") for pairs, r in points]
        xs = [p[0] for p in points]
        ax.errorbar(xs, [e.mean for e in est], yerr=_yerr(est), marker="o", capsize=3, label="Ours (full)")
        if il_val is not None and il_val.episodes is not None and metric in il_val.episodes:
            ref = boot.estimate([il_val.episodes], metric, stream="il val")
            ax.axhline(ref.mean, color="gray", ls="--", label=f"IL, val ({ref.mean:.3f})")
        ax.set_xscale("log")
        ax.set_xticks(xs, [f"{x:,}" for x in xs])  # the sizes themselves: log minor labels overlap
        ax.minorticks_off()
        ax.set_xlabel("fine-tuning pairs (per epoch)")
        ax.set_ylabel(f"val {label}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        numbers.append(f"{label}: " + ", ".join(f"{x:,} pairs {e.mean:.3f} [{e.low:.3f}, {e.high:.3f}]"
                                                 for x, e in zip(xs, est)))
    fig.tight_layout()
    name = "figures/finetune_data.png"
    _save(fig, out_dir / name)
    caption = ("Ours fine-tuned on the first N train demonstrations (the `finetune_data` sweep, "
               "`training.finetune.episodes`; the budget stays in epochs over those pairs), evaluated on val. "
               + "; ".join(numbers) + "." + ("" if il_val is not None else " No IL val run for the reference line "
                                             f"(`python -m navllm.run +variant=il profile={profile} eval.split=val`)."))
    return Figure(name, "Does Ours improve with data?", caption)


def finetune_data_runs(client, experiment_id: str, scratch: Path, profile: str, composed=None,
                       notes: list[str] | None = None) -> tuple[list[tuple[int, EvalRun]], EvalRun | None]:
    """The finetune_data sweep's FINISHED val trials of `full` as (pairs per epoch, eval run), the
    latest per size, and the latest FINISHED IL eval run on val (the reference line), if any.
    `composed` (a store.ComposedKeys): only the runs the config composed now makes, each at its
    own identity and (trials) its number of demonstrations; the others are named in `notes`."""
    from navllm.report.store import search_eval_runs

    runs = [EvalRun(r, client, scratch) for r in search_eval_runs(client, experiment_id)]
    runs = [r for r in runs if r.run.info.status == "FINISHED" and r.tags.get("navllm.profile", profile) == profile
            and r.identity is not None and r.identity["split"] == "val"]
    trials = [r for r in runs if r.variant == OURS and r.is_sweep_trial and r.sweep_study().startswith("finetune_data")]
    il = [r for r in runs if r.variant == "il" and not r.is_sweep_trial and r.episodes is not None]
    if composed is not None:
        def at_own(r: EvalRun) -> dict:
            ident = r.identity
            own = {"eval.split": "val", "eval.episodes": int(ident["episodes"]),
                   "eval.max_steps": int(ident["max_steps"]), "eval.mode": ident["mode"]}
            demos = ((r.config or {}).get("training") or {}).get("finetune", {}).get("episodes")
            return own if r.variant == "il" else {**own, "training.finetune.episodes": demos}
        notes = notes if notes is not None else []
        trials = composed.current(trials, OURS, at_own, notes, "the finetune_data sweep's trials")
        il = composed.current(il, "il", at_own, notes, "IL's val runs")
    by_pairs: dict[int, EvalRun] = {}
    for r in sorted(trials, key=lambda r: r.start_time):
        train_id = r.upstream.get(FINETUNE_STAGE)
        if train_id is None or r.episodes is None:
            continue
        pairs = client.get_run(train_id).data.params.get("pairs_per_epoch")
        if pairs is not None:
            by_pairs[int(pairs)] = r  # the latest trial per size
    return sorted(by_pairs.items()), (max(il, key=lambda r: r.start_time) if il else None)
