"""Benchmark: constrained answer decoding vs transformers' generate of the whole answer.

    python -m navllm.bench decode [--envs 8] [--train-steps 200] [--reps 5] [--seed 0] [--threads N]
                                  [--device cpu|auto|cuda|cuda:N]

Builds the tiny LLM (random init), trains the whole NavLLM (llm.trainable=all) for a few
hundred seeded steps on synthetic batches through the real path (collector prompt with
observation and history soft tokens, suggested probabilities as text, answers = the paper's
targets mix_targets(P_SOTA, a random demo action, a random collision mask, 0.8)) so greedy
generation writes template-following answers, then decodes one batch of `--envs` prompts
both ways and prints ONE JSON line:

Timings are the fastest of --reps calls after a warm-up, the methods taking turns, on 1 torch
thread and on --threads (default torch's own: the machine's cores); each headline rate is its
method at its faster thread count (`naive_threads`, `constrained_threads`; every setting in
`by_threads`; 1 thread is the eval's setting, where simulator workers share the cores). The
constrained decoder keeps the prompts' leading text in its PrefixCache from the warm-up call on,
as an evaluation does from its first steps (one entry per goal).

  naive_steps_per_s        env-steps/s of greedy `generate` (whole answer) on the spliced batch
  constrained_steps_per_s  env-steps/s of decode_distribution (forced template + greedy digits)
  speedup                  constrained / naive
  same_actions             both pick the same action on every prompt
  same_answers             the answers are identical on every prompt
  template_rate            fraction of generate's answers that follow the template exactly
  act_*_steps_per_s        the same through NavLLM.act (prompt rendering + splicing included)
  by_threads               naive, constrained and speedup at each thread count
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import numpy as np
import torch


def synthetic_batch(rng: np.random.Generator, n: int, obs_dim: int, hist_dim: int, window=None) -> dict:
    from navllm.models.targets import mix_targets
    suggested = rng.dirichlet(np.full(6, 0.6), size=n)
    blocked = np.zeros((n, 6), bool)
    blocked[:, 1] = rng.random(n) < 0.3  # move_forward blocked 30% of the time
    targets = mix_targets(suggested, rng.integers(0, 6, n), blocked, 0.8)
    return {"goal": rng.integers(0, 6, n),
            "obs_features": torch.as_tensor(rng.standard_normal((n, 32, obs_dim)), dtype=torch.float32),
            "history_features": torch.as_tensor(rng.standard_normal((n, hist_dim)), dtype=torch.float32),
            "suggested_probs": suggested, "target_probs": targets}


def train(model, steps: int, batch_size: int, lr: float, seed: int, obs_dim: int, hist_dim: int, log) -> float:
    rng = np.random.default_rng(seed)
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    model.train()
    loss = torch.tensor(0.0)
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, (step + 1) / 20) * (0.1 + 0.9 * (1 - step / steps))
        loss = model(synthetic_batch(rng, batch_size, obs_dim, hist_dim))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            log(f"train step {step} loss {loss.item():.4f}")
    model.eval()
    return loss.item()


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def _rates(fns: dict, n_envs: int, reps: int, threads=(None,)) -> dict:
    """env-steps/s of each function on each thread count, {(name, threads): rate}: the fastest of
    `reps` timed calls after one warm-up, all settings taking turns in every repetition so that a
    slow spell of the shared machine hits them alike (the minimum is the least disturbed one).
    The outputs of the last calls are under `outputs`, by the same keys."""
    best, outs = {}, {}
    for rep in range(reps + 1):
        for n_threads in threads:
            if n_threads is not None:
                torch.set_num_threads(n_threads)
            for name, fn in fns.items():
                _sync()
                t = time.perf_counter()
                outs[(name, n_threads)] = fn()
                _sync()  # a CUDA call returns before its kernels finish
                if rep > 0:  # rep 0 is the warm-up
                    key = (name, n_threads)
                    best[key] = min(best.get(key, float("inf")), time.perf_counter() - t)
    rates = {key: n_envs / b for key, b in best.items()}
    rates["outputs"] = outs
    return rates


def main(argv=None) -> int:
    run(argv)
    return 0


def run(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench decode", description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--train-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads(),
                    help="torch threads to try besides 1 (default: torch's default, the machine's cores)")
    ap.add_argument("--device", default="cpu", help="auto | cpu | cuda | cuda:N (as the `device` key)")
    args = ap.parse_args(argv)
    from navllm.devices import resolve_device
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    from transformers.utils import logging as hf_logging
    hf_logging.disable_progress_bar()
    hf_logging.set_verbosity_error()
    from navllm.models.answers import follows_template, parse_answers, round_hundredths
    from navllm.models.decoding import PrefixCache, answer_length, decode_distribution, generate_answers
    from navllm.models.llm import build_tiny_llm, load_llm
    from navllm.models.navllm_model import NavLLM

    log = lambda msg: print(msg, file=sys.stderr)
    obs_dim, hist_dim = 64, 128
    with tempfile.TemporaryDirectory() as tmp:
        llm_cfg = {"name": "tiny", "seed": args.seed, "vocab_size": 512, "hidden_size": args.hidden,
                   "intermediate_size": 2 * args.hidden, "num_layers": args.layers, "num_heads": 4,
                   "corpus_size": 1000, "pretrain": {"steps": 0}}
        build_tiny_llm(f"{tmp}/llm", llm_cfg, log=log)
        llm, tok = load_llm({**llm_cfg, "path": f"{tmp}/llm", "trainable": "all"})
    model = NavLLM({"history": "collector", "output": "distribution", "seed": args.seed,
                    "history_qformer": {"hidden_size": 64, "num_layers": 1, "num_heads": 4, "intermediate_size": 128}},
                   llm, tok, obs_dim=obs_dim, history_dim=hist_dim).to(device)
    t0 = time.perf_counter()
    final_loss = train(model, args.train_steps, args.batch_size, args.lr, args.seed, obs_dim, hist_dim, log)
    train_s = time.perf_counter() - t0

    batch = synthetic_batch(np.random.default_rng(args.seed + 1), args.envs, obs_dim, hist_dim)
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
    n_new = answer_length(model.template) + 2
    torch.set_grad_enabled(False)
    proposal = np.stack([round_hundredths(p) for p in batch["suggested_probs"]])
    prefix_cache = PrefixCache(llm)  # filled by the warm-up call, as by an evaluation's first steps
    fns = {"prefill": lambda: llm(inputs_embeds=sp.inputs_embeds, attention_mask=sp.attention_mask,
                                  position_ids=sp.position_ids, logits_to_keep=1),
           "naive": lambda: generate_answers(llm, tok, sp.inputs_embeds, sp.attention_mask, n_new),
           "constrained": lambda: decode_distribution(llm, sp.inputs_embeds, sp.attention_mask, model.template,
                                                      proposal, prefix_cache, sp.text_prefixes)}
    thread_counts = sorted({1, args.threads})
    rates = _rates(fns, args.envs, args.reps, thread_counts)
    torch.set_num_threads(args.threads)
    # each method at its faster thread count: neither is handicapped by a setting that suits the other
    best = {name: max(thread_counts, key=lambda t: rates[(name, t)]) for name in fns}
    naive_rate, cons_rate, prefill_rate = (rates[(n, best[n])] for n in ("naive", "constrained", "prefill"))
    fallback = batch["suggested_probs"]
    same_actions, same_answers = True, True
    for t in thread_counts:  # the answers on every thread count
        texts, res = rates["outputs"][("naive", t)], rates["outputs"][("constrained", t)]
        cons_texts = [tok.decode(ids, skip_special_tokens=True) for ids in res["ids"]]
        naive = parse_answers(texts, "distribution", fallback)
        cons = parse_answers(cons_texts, "distribution", fallback)
        same_actions &= bool((naive.actions == cons.actions).all())
        same_answers &= all(a == b for a, b in zip(texts, cons_texts))
    template_rate = float(np.mean([follows_template(t) for t in texts]))
    act = _rates({"naive": lambda: model.act(batch, "generate"), "constrained": lambda: model.act(batch)},
                 args.envs, args.reps)
    result = {
        "bench": "decode", "envs": args.envs, "train_steps": args.train_steps, "final_train_loss": round(final_loss, 4),
        "train_s": round(train_s, 1), "answer_tokens": n_new - 2,
        "naive_steps_per_s": round(naive_rate, 2), "constrained_steps_per_s": round(cons_rate, 2),
        "speedup": round(cons_rate / naive_rate, 2),
        "prefill_only_steps_per_s": round(prefill_rate, 2),   # one forward of the whole prompt, nothing decoded
        "same_actions": same_actions, "same_answers": same_answers,
        "template_rate": round(template_rate, 3), "naive_parse_failures": naive.failures,
        "act_naive_steps_per_s": round(act[("naive", None)], 2),
        "act_constrained_steps_per_s": round(act[("constrained", None)], 2),
        "distinct_actions": int(len(set(cons.actions.tolist()))), "constrained_forwards": res["forwards"],
        "device": str(device), "naive_threads": best["naive"], "constrained_threads": best["constrained"],
        "by_threads": {str(t): {"naive_steps_per_s": round(rates[("naive", t)], 2),
                                "constrained_steps_per_s": round(rates[("constrained", t)], 2),
                                "speedup": round(rates[("constrained", t)] / rates[("naive", t)], 2)}
                       for t in thread_counts},
    }
    torch.set_grad_enabled(True)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    sys.exit(main())
