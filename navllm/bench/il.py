"""IL training update throughput: `python -m navllm.bench il [--updates 20] [--cache-dir DIR]`.

Builds the small profile's world, demos and segmenter in a scratch stage cache (the same
overrides as `bench eval`: 40 train episodes, the segmenter's training cut to `--train-scale`),
replays the demos once, then runs navllm.training.il.train_il for `--updates` updates at
small's policy and batch sizes (8 streams x 64 steps) and prints ONE JSON line:

  update_ms        mean wall time of one update (gather the rollout, forward, backward, clip,
                   AdamW step, metrics), the first `--warmup` updates left out
  update_ms_each   every timed update, to read the spread on a loaded machine
  update_cpu_ms    the same in this process's CPU time (less swayed by other processes' load)
  steps_per_s      demo steps trained per second (rollout_length x batch_episodes / update time)
  weights_sha256   a digest of the trained weights (two code versions that train alike agree)
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
import types

from navllm.bench import add_cache_dir_argument, run_in_cache_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m navllm.bench il", description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=20, help="updates to run")
    ap.add_argument("--warmup", type=int, default=3, help="first updates left out of the mean")
    ap.add_argument("--train-scale", type=float, default=0.05, help="fraction of small's segmenter training")
    add_cache_dir_argument(ap)
    ap.add_argument("override", nargs="*", help="more config overrides (key=value)")
    args = ap.parse_args(argv)
    if args.updates <= args.warmup:
        raise SystemExit(f"--updates={args.updates} must exceed --warmup={args.warmup}")
    return run_in_cache_dir(args, run)


def run(args) -> dict:
    import mlflow
    import numpy as np
    import torch

    from navllm import stages
    from navllm.bench.eval import _overrides
    from navllm.config import load_config
    from navllm.demos import load_demos, replay
    from navllm.models.segmenter import load_segmenter
    from navllm.pipeline import segmenter_of, setup_run
    from navllm.training import il

    eval_args = types.SimpleNamespace(train_scale=args.train_scale, cache_dir=args.cache_dir, episodes=16,
                                      max_steps=60, override=args.override)
    cfg = load_config(_overrides(eval_args))
    ctx = setup_run(cfg)
    mlflow.set_tracking_uri(cfg.tracking.uri)
    world = stages.world_stage(ctx, "train")
    demos = stages.demos_stage(ctx, world)
    segmenter = load_segmenter(stages.segmenter_checkpoint(segmenter_of(ctx, world, demos)))
    arrays = replay(load_demos(demos.path(stages.DEMOS_FILE)), cfg.sim, num_workers=int(cfg.workers),
                    progress=False)

    # one timestamp per update: train_il logs train/loss once per update, after its optimizer step
    stamps, cpu_stamps = [], []
    def log_metric(name, value, step):
        if name == "train/loss":
            stamps.append(time.perf_counter())
            cpu_stamps.append(time.process_time())

    cfg.training.il.updates = args.updates
    cfg.training.il.checkpoint_every = args.updates
    with tempfile.TemporaryDirectory() as workdir:
        start, cpu_start = time.perf_counter(), time.process_time()
        final = il.train_il(arrays, cfg, workdir, log_metric=log_metric, progress=False, device="cpu",
                            segmenter=segmenter)
        from navllm.checkpoints import load_weights
        weights = load_weights(final)
    digest = hashlib.sha256()
    for key in sorted(weights):
        digest.update(key.encode())
        digest.update(weights[key].contiguous().numpy().tobytes())
    each = np.diff(np.array([start, *stamps]))[args.warmup:] * 1000  # ms; the first includes data prep
    cpu = np.diff(np.array([cpu_start, *cpu_stamps]))[args.warmup:] * 1000
    rollout = int(cfg.training.il.rollout_length) * int(cfg.training.il.batch_episodes)
    return {"bench": "il", "profile": "small", "updates": args.updates, "warmup": args.warmup,
            "update_ms": round(float(each.mean()), 1), "update_ms_each": [round(float(x), 1) for x in each],
            "update_cpu_ms": round(float(cpu.mean()), 1),
            "steps_per_s": round(rollout / (each.mean() / 1000), 1), "threads": torch.get_num_threads(),
            "weights_sha256": digest.hexdigest()[:16]}


if __name__ == "__main__":
    sys.exit(main())
