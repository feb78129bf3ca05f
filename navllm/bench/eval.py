"""Evaluation throughput: `python -m navllm.bench eval [--episodes 16] [--max-steps 60]`.

Builds the stages a NavLLM full evaluation needs on the small profile (world, demos, llm,
obs_encoder, train_il, examples, finetune) in a scratch cache, with training cut short
(`--train-scale`, default 0.05 of small's updates, iterations and steps; 40 train episodes):
this bench measures speed, not quality, and a briefly trained model decodes with about as many
forwards as a fully trained one (the forward count is printed). Then it evaluates the first
`--episodes` val episodes of small (`--max-steps` each, eval.num_envs envs) with NavLLM full and
with the IL policy (sampled, as eval.deterministic=false), and prints ONE JSON line:

  navllm_eval_steps_per_s  env-steps/s of the NavLLM full evaluation (navllm.eval.evaluate)
  llm_alone_steps_per_s    the same agent (LLM, encoder and collector) replayed on the recorded
                           observation batches of that evaluation, no simulator
  il_eval_steps_per_s      env-steps/s of the IL evaluation on the same episodes
  eval_over_llm_alone      navllm_eval / llm_alone (goal: >= 0.85, simulation hidden behind compute)
  shares                   fractions of the NavLLM evaluation's wall time: `llm` (prompts,
                           projections and decoding: NavLLM.act), `collector_encoder` (the IL
                           collector and the observation encoder), `simulator` (env steps and
                           resets the calling process does itself), `transfer` (the rest of the
                           vector env's step and reset: pipes, shared-memory copies and waiting
                           for the worker's share), `other` (the evaluation loop's bookkeeping)
  decode_forwards_per_step LLM forwards per decoded batch
  episodes_sha256          a digest of every NavLLM and IL episode record (actions, path, metrics):
                           two code versions that act alike agree, to the last bit of the path

The shares come from timers wrapped around those calls in this process; the worker's own
rendering runs beside the caller's and shows only as the wait under `transfer`.
`--ops N` also profiles the replay (torch.profiler) and prints its N costliest operators, by
their own CPU time, to stderr: where a step's compute goes, below the shares.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import sys
import time
from collections import defaultdict

import numpy as np

from navllm.bench import add_cache_dir_argument, run_in_cache_dir


class Timers:
    """Seconds spent in wrapped callables, by name (nested timers are not subtracted)."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.calls = defaultdict(int)

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t
                self.calls[name] += 1
        return timed


def _overrides(args) -> list[str]:
    s = args.train_scale
    scaled = lambda n: max(2, int(round(n * s)))
    return ["+variant=full", "profile=small", f"cache_dir={args.cache_dir}/.navllm_cache",
            f"tracking.uri=sqlite:///{args.cache_dir}/mlflow.db",
            "sim.splits.train.episodes=40", "sim.splits.train.scenes=8",
            f"training.il.updates={scaled(900)}", f"training.finetune.iterations={scaled(800)}",
            "training.finetune.episodes=16", f"training.finetune.warmup={scaled(50)}",
            f"training.finetune.checkpoint_every={scaled(800)}", f"obs_encoder.pretrain.steps={scaled(600)}",
            "obs_encoder.pretrain.episodes=16", f"obs_encoder.pretrain.checkpoint_every={scaled(600)}",
            f"llm.pretrain.steps={scaled(300)}", f"training.segmenter.steps={scaled(1000)}",
            f"training.align.steps={scaled(300)}", "training.align.episodes=16",
            f"training.align.checkpoint_every={scaled(300)}", "eval.split=val", f"eval.episodes={args.episodes}",
            f"eval.max_steps={args.max_steps}",
            *args.override]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench eval", description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16, help="val episodes of small to evaluate")
    ap.add_argument("--max-steps", type=int, default=60, help="step limit per episode")
    ap.add_argument("--train-scale", type=float, default=0.05, help="fraction of small's training to run")
    ap.add_argument("--ops", type=int, default=0, help="print the replay's N costliest torch operators (stderr)")
    add_cache_dir_argument(ap)
    ap.add_argument("override", nargs="*", help="more config overrides (key=value)")
    args = ap.parse_args(argv)
    from transformers.utils import logging as hf_logging
    hf_logging.disable_progress_bar()
    hf_logging.set_verbosity_error()
    return run_in_cache_dir(args, run)


def run(args) -> dict:
    import mlflow
    import torch

    from navllm import agents, stages
    from navllm.config import load_config
    from navllm.eval.evaluate import evaluate
    from navllm.pipeline import segmenter_of, setup_run
    from navllm.sim import vector
    from navllm.validate import check_config

    cfg = load_config(_overrides(args))
    check_config(cfg)
    t0 = time.perf_counter()
    ctx = setup_run(cfg)
    mlflow.set_tracking_uri(cfg.tracking.uri)
    # the stages of navllm.pipeline.run_navllm, in its order
    world = stages.world_stage(ctx, "train")
    demos = stages.demos_stage(ctx, world)
    llm = stages.llm_stage(ctx, world)
    obs_enc = stages.obs_encoder_stage(ctx, world, demos)
    align = stages.align_stage(ctx, world, demos, llm, obs_enc)
    il = stages.il_stage(ctx, world, demos, segmenter_of(ctx, world, demos))
    examples = stages.examples_stage(ctx, world, demos, il, obs_enc)
    finetuned = stages.finetune_stage(ctx, examples, llm, obs_enc, il, align)
    build_s = time.perf_counter() - t0
    eval_world = stages.world_stage(ctx, str(cfg.eval.split))
    episodes = stages.load_episodes_of(eval_world, cfg.eval.split)[: int(cfg.eval.episodes)]
    make_env = stages.env_factory(cfg, cfg.eval.split)
    num_envs = int(cfg.eval.num_envs)
    make_navllm, _ = agents.navllm_agent(cfg, llm, obs_enc, il, finetuned, align)

    # --- NavLLM full, timed by part; every act call's inputs recorded for the replay
    timers, calls = Timers(), []
    agent = make_navllm()
    agent.collector.act = timers.wrap("collector_encoder", agent.collector.act)
    agent.model.obs_features = timers.wrap("collector_encoder", agent.model.obs_features)
    agent.model.act = timers.wrap("llm", agent.model.act)
    forwards = []
    from navllm.models import navllm_model
    decode = navllm_model.decode_distribution
    def counted(*a, **kw):
        out = decode(*a, **kw)
        forwards.append(out["forwards"])
        return out
    navllm_model.decode_distribution = counted
    start_episode, act = agent.start_episode, agent.act
    agent.start_episode = lambda env, ep: (calls.append(("start", env, ep)), start_episode(env, ep))[1]
    agent.act = lambda obs, envs: (calls.append(("act", {k: np.array(v) for k, v in obs.items()}, np.array(envs))),
                                   act(obs, envs))[1]
    share_step, share_reset = vector.EnvShare.step, vector.EnvShare.reset
    venv_step, venv_reset = vector.ObjectNavVectorEnv.step, vector.ObjectNavVectorEnv.reset
    vector.EnvShare.step = timers.wrap("simulator", share_step)  # the caller's share (workers are spawned)
    vector.EnvShare.reset = timers.wrap("simulator", share_reset)
    vector.ObjectNavVectorEnv.step = timers.wrap("vector_env", venv_step)
    vector.ObjectNavVectorEnv.reset = timers.wrap("vector_env", venv_reset)
    try:
        t = time.perf_counter()
        records = evaluate(agent, episodes, make_env, num_envs=num_envs, progress=False)
        navllm_s = time.perf_counter() - t
    finally:
        vector.EnvShare.step, vector.EnvShare.reset = share_step, share_reset
        vector.ObjectNavVectorEnv.step, vector.ObjectNavVectorEnv.reset = venv_step, venv_reset
        navllm_model.decode_distribution = decode
    steps = sum(r["steps"] for r in records)
    sec = timers.seconds
    shares = {"llm": sec["llm"], "collector_encoder": sec["collector_encoder"],
              "simulator": sec["simulator"], "transfer": sec["vector_env"] - sec["simulator"]}
    shares["other"] = navllm_s - sum(shares.values())
    shares = {k: round(v / navllm_s, 3) for k, v in shares.items()}

    # --- the same agent replayed on the recorded batches: no simulator
    replay = make_navllm()
    replay.reset(num_envs)
    alone_s = 0.0
    with torch.profiler.profile() if args.ops else contextlib.nullcontext() as profile:
        for call in calls:
            if call[0] == "start":
                replay.start_episode(call[1], call[2])
            else:
                t = time.perf_counter()
                replay.act(call[1], call[2])
                alone_s += time.perf_counter() - t
    if args.ops:  # the profiler's own overhead inflates alone_s: compare rates without --ops
        print(profile.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.ops), file=sys.stderr)

    # --- IL, sampled as eval.deterministic=false
    make_il, _ = agents.policy_agent(cfg, il, "il")
    t = time.perf_counter()
    il_records = evaluate(make_il(), episodes, make_env, num_envs=num_envs, progress=False)
    il_s = time.perf_counter() - t
    il_steps = sum(r["steps"] for r in il_records)

    eval_rate, alone_rate = steps / navllm_s, steps / alone_s
    return {"bench": "eval", "profile": "small", "episodes": len(episodes), "max_steps": int(cfg.eval.max_steps),
            "num_envs": num_envs, "train_scale": args.train_scale, "build_s": round(build_s, 1),
            "navllm_eval_steps_per_s": round(eval_rate, 2), "llm_alone_steps_per_s": round(alone_rate, 2),
            "il_eval_steps_per_s": round(il_steps / il_s, 2), "eval_over_llm_alone": round(eval_rate / alone_rate, 3),
            "shares": shares, "navllm_env_steps": steps, "il_env_steps": il_steps,
            "decode_forwards_per_step": round(float(np.mean(forwards)), 2) if forwards else None,
            "navllm_success": round(float(np.mean([r["success"] for r in records])), 3),
            "episodes_sha256": hashlib.sha256(json.dumps([records, il_records], sort_keys=True,
                                                         default=str).encode()).hexdigest()[:16]}


if __name__ == "__main__":
    sys.exit(main())
