"""`python -m navllm.probe +variant=NAME [profile=...] [overrides] [--truth] [--out FILE] [--cfg job]`

What the NavLLM's inputs carry about the demonstrated action, apart from the LLM. Small
classifiers ("probes") read one input at a time, beside the goal, and predict the
demonstrator's action. They train on the fine-tuning examples (train homes) and are scored on
the val homes' demonstration steps (the held-out curve's steps, `heldout_examples`). An input
whose probe does no better than the goal alone gives the LLM nothing to learn the action from:
the soft-token shuffle (`navllm.teacher_forced`) then shows the LLM ignoring it, rightly.

Inputs (each beside the goal's one-hot):
- `goal`: the goal alone, the floor;
- `observation`: the frozen observation encoder's 32 query tokens of the current frame;
- `history`: the frozen history collector's state (the history tokens' source);
- `suggestion`: the collector's suggested action probabilities (the prompt's text);
- `observation+history`: both;
- with `--truth`, also `truth` and `history+truth`: what the observation encoder is pretrained
  to read off the frame, taken from the simulator's ground truth (which categories are in view,
  where on its grid, and each cell's mean depth). They bound what a better-trained encoder with
  those targets could give the LLM. Ground truth scores a method here; it never feeds one.

Token features are reduced to their first `--components` principal directions (fitted on the
train steps) and standardised; each probe is a one-hidden-layer MLP (it can condition a token
on the goal, as the LLM can) trained with Adam on full batches, seeded. It builds (or reuses)
the stages up to the examples, as `navllm.run` does; it fine-tunes nothing and evaluates
nothing in the simulator. Printed as a table and one JSON line (`--out FILE` also writes it):
per input, the val accuracy, NLL and STOP recall, and the train accuracy.
"""
from __future__ import annotations

import argparse
import logging
import sys

import torch
import torch.nn.functional as F

from navllm.sim.actions import NUM_ACTIONS, STOP
from navllm.sim.categories import NUM_CATEGORIES

log = logging.getLogger("navllm.probe")

INPUTS = ("goal", "observation", "history", "suggestion", "observation+history")
TRUTH_INPUTS = ("truth", "history+truth")
HIDDEN = 128          # the MLP probe's hidden width
STEPS = 400           # full-batch Adam steps
LR = 3e-3
WEIGHT_DECAY = 1e-2


def reduce(train: torch.Tensor, val: torch.Tensor, components: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Project (N, D) features onto the train steps' first principal directions, standardised."""
    mean = train.mean(0)
    k = min(components, train.shape[1], train.shape[0])
    _, _, v = torch.pca_lowrank(train - mean, q=k, center=False, niter=4)
    tr, va = (train - mean) @ v, (val - mean) @ v
    scale = tr.std(0).clamp_min(1e-6)
    return tr / scale, va / scale


def inputs_of(examples: dict, held: dict, components: int) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Each probe's (train, val) input matrices (with `truth` in both: TRUTH_INPUTS too)."""
    def goal(ex):
        return F.one_hot(ex["goal"].long(), NUM_CATEGORIES).float()

    obs = reduce(examples["obs_features"].float().flatten(1), held["obs_features"].float().flatten(1), components)
    hist = reduce(examples["history_features"].float(), held["history_features"].float(), components)
    sugg = tuple(ex["p_sota"].float().clamp_min(1e-6).log() for ex in (examples, held))
    parts = {"goal": (), "observation": (obs,), "history": (hist,), "suggestion": (sugg,),
             "observation+history": (obs, hist)}
    if "truth" in examples:
        truth = (examples["truth"].float(), held["truth"].float())
        parts.update({"truth": (truth,), "history+truth": (hist, truth)})
    return {name: tuple(torch.cat([goal(ex)] + [p[i] for p in parts[name]], 1) for i, ex in enumerate((examples, held)))
            for name in parts}


def fit_probe(x: torch.Tensor, y: torch.Tensor, xv: torch.Tensor, yv: torch.Tensor, seed: int,
              steps: int = STEPS) -> dict[str, float]:
    torch.manual_seed(seed)
    probe = torch.nn.Sequential(torch.nn.Linear(x.shape[1], HIDDEN), torch.nn.ReLU(), torch.nn.Linear(HIDDEN, NUM_ACTIONS))
    opt = torch.optim.Adam(probe.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        F.cross_entropy(probe(x), y).backward()
        opt.step()
    with torch.no_grad():
        logits = probe(xv)
        chosen = logits.argmax(1)
        stops = yv == STOP
        return {"val_accuracy": float((chosen == yv).float().mean()),
                "val_nll": float(F.cross_entropy(logits, yv)),
                "val_stop_recall": float((chosen[stops] == STOP).float().mean()) if stops.any() else float("nan"),
                "train_accuracy": float((probe(x).argmax(1) == y).float().mean())}


def probe_features(examples: dict, held: dict, components: int = 64, seed: int = 0, steps: int = STEPS) -> dict:
    """Every input's probe scores (over the steps fine-tuning trains on), and the action marginal's val NLL."""
    def trained_steps(ex):
        keep = ex["train_mask"] > 0 if "train_mask" in ex else torch.ones(len(ex["actions"]), dtype=torch.bool)
        return {k: v[keep] for k, v in ex.items()
                if k in ("goal", "obs_features", "history_features", "p_sota", "actions", "truth")}

    torch.manual_seed(seed)  # pca_lowrank's random projections
    examples, held = trained_steps(examples), trained_steps(held)
    if "history_features" not in examples:
        raise ValueError("the examples carry no history features: probe a variant with the collector "
                         "(e.g. +variant=full), not consecutive_obs")
    y, yv = examples["actions"].long(), held["actions"].long()
    marginal = torch.bincount(y, minlength=NUM_ACTIONS).float().add(1).div(len(y) + NUM_ACTIONS)
    result = {"train_steps": int(len(y)), "val_steps": int(len(yv)), "components": int(components), "seed": int(seed),
              "steps": int(steps), "marginal_val_nll": float(-marginal.log()[yv].mean()), "probes": {}}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # matrices this narrow train faster on one thread than on several
    try:
        for name, (x, xv) in inputs_of(examples, held, components).items():
            result["probes"][name] = fit_probe(x, y, xv, yv, seed, steps)
            log.info("probe %-20s %s", name, "  ".join(f"{k} {v:.3f}" for k, v in result["probes"][name].items()))
    finally:
        torch.set_num_threads(threads)
    return result


def truth_of(cfg, demo_list: list, examples: dict) -> torch.Tensor:
    """(N, D) the encoder's pretraining targets from ground truth for every step of `demo_list`,
    the demonstrations behind `examples` (row for row, checked by their actions)."""
    import numpy as np

    from navllm.demos import replay
    from navllm.models.obs_encoder import pretrain_targets

    arrays = replay(demo_list, cfg.sim, num_workers=int(cfg.workers), progress=True)
    cat = lambda key: np.concatenate([a[key] for a in arrays])  # noqa: E731
    if not np.array_equal(cat("actions"), examples["actions"].numpy()):
        raise ValueError("--truth: the replayed demonstrations do not match the examples' steps (were the "
                         "examples built from another demos entry?); rebuild the examples stage")
    presence, cells, depth = pretrain_targets(cat("semantic"), cat("depth"), int(cfg.obs_encoder.pretrain.grid))
    return torch.cat([presence, cells, depth], 1)


def probe(cfg, components: int = 64, seed: int = 0, truth: bool = False) -> dict:
    """Build (or reuse) the variant's feature stages as navllm.run does, then probe them."""
    from navllm.demos import generate_demos, load_demos, training_demos
    from navllm.pipeline import segmenter_of, setup_run
    from navllm.stages import (DEMOS_FILE, EXAMPLES_FILE, demos_stage, examples_stage, heldout_examples_stage,
                               il_stage, load_episodes_of, obs_encoder_stage, world_stage)
    from navllm.training.finetune import load_examples

    if "variant" not in cfg or cfg.variant.kind != "navllm":
        raise ValueError("probe reads a NavLLM variant's features: pass +variant=full (or another NavLLM "
                         "variant with the history collector)")
    if cfg.model.history != "collector":
        raise ValueError(f"+variant={cfg.variant.name} has model.history={cfg.model.history}: the probe "
                         "needs the collector's history features (e.g. +variant=full)")
    ctx = setup_run(cfg)
    world = world_stage(ctx, "train")
    demos = demos_stage(ctx, world)
    obs_enc = obs_encoder_stage(ctx, world, demos)
    il = il_stage(ctx, world, demos, segmenter_of(ctx, world, demos))
    examples = examples_stage(ctx, world, demos, il, obs_enc)
    val_world = world_stage(ctx, "val")
    held = heldout_examples_stage(ctx, val_world, il, obs_enc)
    train_ex, val_ex = load_examples(examples.path(EXAMPLES_FILE)), load_examples(held.path(EXAMPLES_FILE))
    if truth:  # the demonstrations behind each examples entry, as their stages list them
        episodes = cfg.training.finetune.episodes
        train_demos = load_demos(demos.path(DEMOS_FILE))[: None if episodes is None else max(1, int(episodes))]
        val_demos = training_demos(generate_demos(load_episodes_of(val_world, "val"), cfg.sim, cfg.demos,
                                                  progress=True), cfg.demos)
        train_ex["truth"], val_ex["truth"] = truth_of(cfg, train_demos, train_ex), truth_of(cfg, val_demos, val_ex)
    result = probe_features(train_ex, val_ex, components, seed)
    upstream = {"obs_encoder": obs_enc, "train_il": il, "examples": examples, "heldout_examples": held}
    return {"variant": str(cfg.variant.name), "profile": str(cfg.profile.name), "obs_encoder": obs_enc.key,
            "examples": examples.key, "heldout_examples": held.key,
            "upstream": {name: out.run_id for name, out in upstream.items()}, **result}


def summary(result: dict) -> str:
    lines = [f"probes of {result['variant']}'s inputs ({result['profile']}): trained on {result['train_steps']} "
             f"train steps, scored on {result['val_steps']} val steps; the action marginal's val NLL is "
             f"{result['marginal_val_nll']:.3f}",
             f"  {'goal +':22s} {'val acc':>8s} {'val NLL':>8s} {'STOP rec':>9s} {'train acc':>10s}"]
    for name, s in result["probes"].items():
        lines.append(f"  {name:22s} {s['val_accuracy']:8.3f} {s['val_nll']:8.3f} {s['val_stop_recall']:9.3f} "
                     f"{s['train_accuracy']:10.3f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    from navllm.teacher_forced import tool_main

    parser = argparse.ArgumentParser(prog="python -m navllm.probe", description=__doc__.split("\n\n")[1])
    parser.add_argument("--components", type=int, default=64, help="principal directions kept of each token input")
    parser.add_argument("--seed", type=int, default=0, help="seed of the probes' initialisation")
    parser.add_argument("--truth", action="store_true",
                        help="also probe the encoder's pretraining targets from ground truth (replays every demo)")

    def compute(cfg, args) -> dict:
        if args.components < 1:
            parser.error(f"--components {args.components}: need at least 1")
        return probe(cfg, args.components, args.seed, args.truth)

    return tool_main(parser, argv, compute, summary)


if __name__ == "__main__":
    sys.exit(main())
