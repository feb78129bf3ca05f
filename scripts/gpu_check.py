"""The GPU check: the tiny chain end to end on `device=cuda`, then `bench decode` on CUDA.

    python scripts/gpu_check.py [--device cuda] [--keep DIR]

Run it from the repository's venv on a machine with one CUDA GPU, with a CUDA build of the
pinned torch version in that venv (the CPU build that `pip install -e .` pins cannot see a GPU:
reinstall torch from PyTorch's CUDA wheel index for your driver, or use your cluster's module).
It takes a few minutes on one GPU (well under 10) and prints ONE JSON line on stdout (progress
goes to stderr):

  device, gpu, torch, cuda       what ran
  runs.<variant>                 success / spl / episodes of the variant's eval on `device`,
                                 and the wall time of its `navllm.run` (full: world, demos, IL
                                 training, tiny LLM, observation encoder, examples,
                                 fine-tuning with bf16 autocast, evaluation; rl_ft: PPO
                                 fine-tuning of the same IL checkpoint, evaluation)
  cpu_reuse                      the same `full` on device=cpu recomputes no stage (stage keys
                                 do not include the device)
  bench_decode                   `python -m navllm.bench decode --device cuda`'s JSON line
  ok                             every command exited 0 and every check held

Everything runs in a scratch directory (its own stage cache and sqlite MLflow store), removed at
the end unless --keep DIR names one.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TINY = ["profile=tiny", "eval.episodes=4", "eval.max_steps=60"]
VARIANTS = ("full", "rl_ft")


def say(msg: str) -> None:
    print(f"[gpu_check] {msg}", file=sys.stderr, flush=True)


def run(command: list[str], cwd: Path, log: Path, timeout: float) -> tuple[int, float, str]:
    started = time.time()
    say("$ " + " ".join(command))
    with open(log, "w") as out:
        code = subprocess.run(command, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, timeout=timeout).returncode
    text = log.read_text(errors="replace")
    if code != 0:
        say(f"exit {code}; the end of {log}:\n" + "\n".join(text.splitlines()[-30:]))
    return code, time.time() - started, text


def eval_metrics(store: Path, variant: str) -> dict:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{store / 'mlflow.db'}")
    exp = client.get_experiment_by_name("navllm-tiny")
    runs = client.search_runs([exp.experiment_id], f"tags.`navllm.stage` = 'eval' and "
                                                   f"tags.`navllm.variant` = '{variant}'")
    m = runs[0].data.metrics if runs else {}
    return {k: m.get(k) for k in ("success", "spl", "episodes")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cuda or cuda:N")
    ap.add_argument("--keep", default=None, help="a directory to work in and keep (default: a temporary one)")
    args = ap.parse_args()

    import torch

    if not torch.cuda.is_available():
        print(json.dumps({"ok": False, "error": "no CUDA device (torch.cuda.is_available() is False): "
                          "install a CUDA build of torch and run this on a GPU machine"}))
        return 1
    work = Path(args.keep).resolve() if args.keep else Path(tempfile.mkdtemp(prefix="navllm-gpu-check-"))
    work.mkdir(parents=True, exist_ok=True)
    store = [f"cache_dir={work / 'cache'}", f"tracking.uri=sqlite:///{work / 'mlflow.db'}"]
    result = {"device": args.device, "gpu": torch.cuda.get_device_name(torch.device(args.device)),
              "torch": torch.__version__, "cuda": torch.version.cuda, "runs": {}}
    started, ok = time.time(), True
    try:
        for variant in VARIANTS:
            code, wall, _ = run([sys.executable, "-m", "navllm.run", f"+variant={variant}", *TINY, *store,
                                 f"device={args.device}"], work, work / f"{variant}.log", timeout=420)
            ok &= code == 0
            result["runs"][variant] = {"exit": code, "wall_s": round(wall, 1), **eval_metrics(work, variant)}
        # the stages computed on the GPU serve a CPU run as they are: it computes nothing
        code, wall, text = run([sys.executable, "-m", "navllm.run", "+variant=full", *TINY, *store, "device=cpu"],
                               work, work / "full_cpu.log", timeout=120)
        recomputed = text.count(" computing (key")
        result["cpu_reuse"] = {"exit": code, "stages_recomputed": recomputed, "wall_s": round(wall, 1)}
        ok &= code == 0 and recomputed == 0
        bench = subprocess.run([sys.executable, "-m", "navllm.bench", "decode", "--device", args.device],
                               cwd=work, capture_output=True, text=True, timeout=300)
        ok &= bench.returncode == 0
        lines = [line for line in bench.stdout.splitlines() if line.startswith("{")]
        result["bench_decode"] = json.loads(lines[-1]) if lines else {"exit": bench.returncode,
                                                                       "stderr": bench.stderr[-2000:]}
        ok &= result["bench_decode"].get("device", "").startswith("cuda")
    except subprocess.TimeoutExpired as error:
        ok, result["error"] = False, f"timed out: {' '.join(error.cmd)}"
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    result.update(ok=bool(ok), wall_s=round(time.time() - started, 1))
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
