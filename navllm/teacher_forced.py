"""`python -m navllm.teacher_forced +variant=NAME [profile=...] [overrides] [--steps N] [--out FILE] [--cfg job]`

What a NavLLM variant answers on its fine-tuning examples, teacher-forced: each example's
observation, history tokens and prompt are the demonstrator's, not the agent's own rollout, so
the answers show what fine-tuning taught, apart from where the agent's own mistakes lead it.
It builds (or reuses) the variant's stages as `navllm.run` does, up to the fine-tuned model,
and evaluates nothing in the simulator. The model acts as in evaluation (argmax of the decoded
answer, `rows` as the agent's fixed batches).

Printed as a summary and one JSON line (`--out FILE` also writes the JSON):
- `random`: N pool steps drawn with a fixed generator (`--seed`): the shares of the target's
  action (the argmax of the mixed target, or the direct-action target) and of the chosen one,
  `chosen_is_target`, `chosen_is_suggestion` (the collector's most likely action),
  `suggestion_is_target`, `chose_stop` and the confusion matrix (rows target, columns chosen);
- `stop_steps`: every pool step whose target is STOP (up to N): `chose_stop` there;
- direct-action form: `target_nll`, the mean -log p(target phrase) among the six phrases, and
  `marginal_entropy`, the entropy of the targets' shares: `target_nll` close to
  `marginal_entropy` means the answer does not depend on its inputs (fine-tuning taught the
  targets' marginal, nothing conditional);
- `heldout` (when `training.finetune.heldout_every` > 0 builds the val homes' demonstration
  features): navllm.training.heldout's scores on them under `greedy` (constrained) and
  `expected` decoding, the soft-token `shuffle`, and `stop_decoding` (distribution form: at
  the val stop steps, how often greedy digits write STOP as "0.0x" while the model's tenths
  digit says >= 3 with probability > 0.5, and STOP recall under either decoding).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

from navllm.sim.actions import ACTION_NAMES, NUM_ACTIONS, STOP
from navllm.training.heldout import ROWS, HeldOut, stop_decoding

log = logging.getLogger("navllm.teacher_forced")


def action_shares(actions: np.ndarray) -> list[float]:
    return (np.bincount(actions, minlength=NUM_ACTIONS) / max(len(actions), 1)).round(4).tolist()


def entropy(shares) -> float:
    p = np.asarray(shares, dtype=np.float64)
    p = p[p > 0]
    return max(0.0, float(-(p * np.log(p)).sum()))


def answer_stats(model, batch: dict, output: str) -> dict:
    """Teacher-forced answers on one batch of examples, against their targets."""
    out = model.act(batch, rows=ROWS)
    chosen = np.asarray(out.actions, dtype=np.int64)
    if output == "action":
        target = np.asarray(batch["target_action"], dtype=np.int64)
    else:
        target = np.asarray(batch["target_probs"]).argmax(1)
    stats = {"n": int(len(target)), "target_shares": action_shares(target), "chosen_shares": action_shares(chosen),
             "chosen_is_target": float(np.mean(chosen == target)), "chose_stop": float(np.mean(chosen == STOP)),
             "parse_failures": int(out.parse_failures)}
    if "suggested_probs" in batch:
        suggestion = np.asarray(batch["suggested_probs"]).argmax(1)
        stats["chosen_is_suggestion"] = float(np.mean(chosen == suggestion))
        stats["suggestion_is_target"] = float(np.mean(suggestion == target))
    confusion = np.zeros((NUM_ACTIONS, NUM_ACTIONS), dtype=np.int64)
    np.add.at(confusion, (target, chosen), 1)
    stats["confusion"] = confusion.tolist()
    if output == "action":  # out.probs: the six phrases' likelihoods, normalised
        probs = np.asarray(out.probs, dtype=np.float64)
        stats["target_nll"] = float(-np.log(np.clip(probs[np.arange(len(target)), target], 1e-12, None)).mean())
        stats["marginal_entropy"] = entropy(stats["target_shares"])
    return stats


def teacher_forced(cfg, steps: int = 240, seed: int = 0) -> dict:
    """Build the variant's model as navllm.run does and score it on its fine-tuning examples."""
    from navllm.agents import finetuned_navllm_of
    from navllm.pipeline import navllm_chain, setup_run
    from navllm.stages import EXAMPLES_FILE
    from navllm.training.finetune import load_examples, make_batch

    if "variant" not in cfg:
        raise ValueError("teacher_forced needs +variant=NAME (a NavLLM variant, e.g. +variant=full)")
    if cfg.variant.kind != "navllm":
        raise ValueError(f"teacher_forced scores NavLLM variants; +variant={cfg.variant.name} is a baseline "
                         "(pick one of no_ft, consecutive_obs, direct_action, no_collision_check, full)")
    if steps < 1:
        raise ValueError(f"--steps {steps}: need at least 1 example to score")
    ctx = setup_run(cfg)
    chain = navllm_chain(ctx, need_examples=True)
    examples = load_examples(chain.examples.path(EXAMPLES_FILE))
    model = finetuned_navllm_of(cfg, chain.llm, chain.obs_enc, chain.il, chain.finetuned, chain.align).eval()

    m = cfg.model
    pool = torch.nonzero(examples["train_mask"]).squeeze(1)
    actions = examples["actions"][pool]
    g = torch.Generator().manual_seed(int(seed))
    random_idx = pool[torch.randperm(len(pool), generator=g)[:steps]]
    stop_idx = pool[actions == STOP][:steps]

    def batch_of(idx):
        return make_batch(examples, idx, model.history, model.window, float(m.mix_weight), bool(m.collision_check),
                          model.output, str(m.get("direct_target", "demo")))

    log.info("teacher-forced: %d random pool steps and %d stop steps of %d (%s)", len(random_idx), len(stop_idx),
             len(pool), cfg.variant.name)
    stages = {"llm": chain.llm, "obs_encoder": chain.obs_enc, "align": chain.align, "train_il": chain.il,
              "examples": chain.examples, "finetune": chain.finetuned, "heldout_examples": chain.heldout}
    result = {"variant": str(cfg.variant.name), "profile": str(cfg.profile.name), "output": model.output,
              "upstream": {name: out.run_id for name, out in stages.items() if out is not None},
              "finetune": chain.finetuned.key if chain.finetuned is not None else None, "pool": int(len(pool)),
              "pool_stop_steps": int((actions == STOP).sum()), "seed": int(seed),
              "random": answer_stats(model, batch_of(random_idx), model.output)}
    if len(stop_idx):
        result["stop_steps"] = answer_stats(model, batch_of(stop_idx), model.output)
    if chain.heldout is not None:
        held = load_examples(chain.heldout.path(EXAMPLES_FILE))
        scorer = HeldOut(held, m, cfg.training.finetune.heldout_pairs, seed=int(seed))
        log.info("teacher-forced: %d held-out steps of the val homes' demonstrations", len(scorer.index))
        result["heldout"] = {"pairs": int(len(scorer.index)), "greedy": scorer.score(model, "constrained"),
                             "shuffle": scorer.shuffle(model, seed=int(seed)),
                             "stop_decoding": stop_decoding(model, held, m)}
        if model.output == "distribution":
            result["heldout"]["expected"] = scorer.score(model, "expected")
    return result


def summary(result: dict) -> str:
    names = [n.replace("move ", "").replace("turn ", "").replace("look ", "") for n in ACTION_NAMES]
    lines = [f"{result['variant']} ({result['profile']}, {result['output']} answers, finetune "
             f"{result['finetune']}): pool {result['pool']} steps, {result['pool_stop_steps']} STOP"]
    for part in ("random", "stop_steps"):
        s = result.get(part)
        if s is None:
            continue
        line = (f"  {part:10s} n={s['n']:4d}  chosen=target {s['chosen_is_target']:.3f}  chose STOP {s['chose_stop']:.3f}")
        if "chosen_is_suggestion" in s:
            line += f"  chosen=suggestion {s['chosen_is_suggestion']:.3f}  suggestion=target {s['suggestion_is_target']:.3f}"
        if "target_nll" in s and part == "random":
            line += f"  target NLL {s['target_nll']:.3f} vs marginal entropy {s['marginal_entropy']:.3f}"
        lines.append(line)
        lines.append("    shares " + "  ".join(f"{n}: {t:.2f}->{c:.2f}" for n, t, c in
                                              zip(names, s["target_shares"], s["chosen_shares"])) + "  (target->chosen)")
    held = result.get("heldout")
    if held is not None:
        for decode in ("greedy", "expected"):
            if decode in held:
                lines.append(f"  held-out   n={held['pairs']:4d}  {decode:8s} " + "  ".join(
                    f"{k} {v:.3f}" for k, v in held[decode].items()))
        if held["shuffle"]:
            lines.append("  shuffle    " + "  ".join(f"{k} {v:+.3f}" for k, v in held["shuffle"].items()))
        if held["stop_decoding"]:
            sd = held["stop_decoding"]
            lines.append(f"  val STOP steps {sd['stop_steps']}: greedy writes 0.0x {sd['greedy_writes_0_0x']:.3f}, "
                         f"of which tenths>=3 has p>0.5: {sd['greedy_0_0x_tenths_ge3_over_half']:.3f} of all; "
                         f"STOP recall greedy {sd['greedy_stop_recall']:.3f} expected {sd['expected_stop_recall']:.3f}")
    return "\n".join(lines)


def tool_main(parser: argparse.ArgumentParser, argv, compute, summarise) -> int:
    """The diagnostic tools' command line (this module's and navllm.probe's): `parser`'s options
    beside config overrides, plus --out and --cfg job (print the composed, checked config and
    exit, as navllm.run's). Otherwise prints summarise(result) and result as one JSON line, where
    result = compute(cfg, args), and logs it as an MLflow run (navllm.tracking.mlflow_store.
    log_tool_run) tied to the stages in result["upstream"]."""
    from navllm.config import load_config
    from navllm.run import check_or_exit
    from navllm.tracking.mlflow_store import log_tool_run

    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument("--cfg", choices=["job"], default=None,
                        help="print the composed and checked config and exit, as navllm.run's --cfg job")
    args, overrides = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s")
    cfg = load_config(overrides)
    check_or_exit(cfg)
    if args.cfg == "job":
        from omegaconf import OmegaConf

        print(OmegaConf.to_yaml(cfg))
        return 0
    result = compute(cfg, args)
    print(summarise(result))
    line = json.dumps(result)
    print(line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(line + "\n")
    run_id = log_tool_run(cfg, parser.prog.split()[-1], result, result.get("upstream", {}))
    log.info("logged as MLflow run %s (%s)", run_id, cfg.tracking.uri)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m navllm.teacher_forced", description=__doc__.split("\n\n")[1])
    parser.add_argument("--steps", type=int, default=240, help="random pool steps to score (and at most as many stop steps)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draw of random steps")
    return tool_main(parser, argv, lambda cfg, args: teacher_forced(cfg, args.steps, args.seed), summary)


if __name__ == "__main__":
    sys.exit(main())
