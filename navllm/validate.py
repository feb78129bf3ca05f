"""Check the whole composed config before any stage runs: fail in seconds, lose nothing.

A bad value found inside a stage costs the stages before it (a fresh directory trains the
world, the demonstrations and IL first) and leaves a FAILED MLflow run and a `.partial`
entry behind. So `navllm.run`, `navllm.ablate` and the sweeper call `check_config` first;
it raises `ConfigError`, whose one-line message names the key, the value and the fix, and
the entry points print that line and exit 2 (HYDRA_FULL_ERROR=1 adds the traceback).

What is checked here is what a schema cannot express: values against each other (episode
counts against what a split holds, splits that share no home, a mode the method can play), the
file system (checkpoint paths) and the machine (the device). Types and unknown keys are the
schemas' (`navllm/config.py` registers them; composing refuses a wrong one), each group's own
ranges their `__post_init__`'s, which `check_schemas` runs.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from navllm.config_values import ConfigError  # noqa: F401 (raised here; the entry points import it from here)


def bad_value(key: str, value: Any, problem: str, fix: str) -> ConfigError:
    return ConfigError(key, f"{key}={value!r}: {problem}. Fix: {fix}")


def check_config(cfg: DictConfig) -> None:
    """Raise ConfigError on the first value that cannot work; return None when all can."""
    if cfg.get("variant") is None:
        from navllm.config import available_variants

        raise bad_value("variant", None, "no variant chosen",
                          f"add +variant=NAME with NAME one of {', '.join(available_variants())}")
    check_splits(cfg)
    check_eval_split(cfg)  # before the schemas: eval.episodes resolves through eval.split
    check_schemas(cfg)
    check_eval(cfg)
    check_checkpoint_path(cfg, "llm", "a local causal-LM checkpoint saved with save_pretrained")
    check_checkpoint_path(cfg, "obs_encoder", "a local BLIP-2 checkpoint saved with save_pretrained")
    check_devices(cfg)
    for key in ("threads", "workers"):
        if int(cfg[key]) < (1 if key == "threads" else 0):
            raise bad_value(key, cfg[key], "must be >= 1" if key == "threads" else "must be >= 0",
                              f"set {key}=1")


def check_schemas(cfg: DictConfig) -> None:
    """Build every config group's schema, so that its `__post_init__` range checks run (their
    messages name the key, the value and the fix)."""
    from navllm.config import check_model_groups, typed_configs

    try:
        check_model_groups(cfg)
        typed_configs(cfg)
    except ValueError as error:
        raise ConfigError(str(error).split("=", 1)[0], str(error)) from None


def check_splits(cfg: DictConfig) -> None:
    """train, val and test exist and their homes are disjoint: a test home that was also a
    training or tuning home would make every test number optimistic."""
    splits = cfg.sim.splits
    for name in ("train", "val", "test"):
        if name not in splits:
            raise bad_value(f"sim.splits.{name}", None, "missing: navllm needs train, val and test splits",
                            f"define sim.splits.{name} with scenes, seed_offset and episodes (conf/sim/default.yaml)")
    ranges = {n: range(int(splits[n].seed_offset), int(splits[n].seed_offset) + int(splits[n].scenes))
              for n in ("train", "val", "test")}
    names = list(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if set(ranges[a]) & set(ranges[b]):
                raise bad_value(f"sim.splits.{b}.seed_offset", int(splits[b].seed_offset),
                                f"its homes (seeds {ranges[b].start}..{ranges[b].stop - 1}) overlap the {a} split's "
                                f"({ranges[a].start}..{ranges[a].stop - 1})",
                                f"move sim.splits.{b}.seed_offset past {ranges[a].stop - 1} (splits must not share homes)")


def check_eval_split(cfg: DictConfig) -> None:
    splits = cfg.sim.splits
    if str(cfg.eval.split) not in splits:
        raise bad_value("eval.split", str(cfg.eval.split), f"no such split (sim.splits has {', '.join(splits)})",
                          f"set eval.split to one of {', '.join(splits)}")


def check_eval(cfg: DictConfig) -> None:
    """eval.episodes against what its split holds; eval.mode against the method."""
    split = str(cfg.eval.split)
    available = cfg.sim.splits[split].episodes
    if not 1 <= cfg.eval.episodes <= available:
        raise bad_value("eval.episodes", cfg.eval.episodes,
                          f"must be a whole number from 1 to the {available} episodes split {split!r} holds",
                          f"set eval.episodes between 1 and {available}, or raise "
                          f"sim.splits.{split}.episodes")
    kind = cfg.variant.kind if cfg.get("variant") is not None else None
    if kind == "semexp" and str(cfg.eval.mode) == "sampled":
        raise bad_value("eval.mode", "sampled", "SemExp plans deterministically: it has no action distribution "
                        "to sample from", "set eval.mode=default or argmax for +variant=semexp")


def check_checkpoint_path(cfg: DictConfig, group: str, what: str) -> None:
    """A user-given checkpoint directory: it exists, is a transformers checkpoint, and holds
    safetensors weights (navllm never unpickles a checkpoint it is handed)."""
    node = cfg.get(group)
    path = node.get("path") if node is not None else None
    if path is None:
        if node is not None and node.name in ("hf", "blip2"):
            raise bad_value(f"{group}.path", None, f"{group}={node.name} loads {what}",
                              f"set {group}.path=DIR")
        return
    directory = Path(str(path)).expanduser()
    if not directory.is_dir():
        raise bad_value(f"{group}.path", str(path), "no such directory", f"point {group}.path at {what}")
    if group == "obs_encoder" and node.name == "sim_pretrained":
        return  # an obs_encoder stage's own output directory (navllm's format, safetensors)
    if not (directory / "config.json").is_file():
        raise bad_value(f"{group}.path", str(path), "not a transformers checkpoint (no config.json)",
                          f"point {group}.path at {what}")
    if not any(directory.glob("*.safetensors")):
        found = sorted(p.name for p in directory.glob("*.bin"))
        raise bad_value(f"{group}.path", str(path),
                          "holds no *.safetensors weights" + (f" (only {', '.join(found[:3])})" if found else ""),
                          "navllm loads safetensors only, never pickled weights: convert the checkpoint "
                          "(load it once yourself and save_pretrained(DIR, safe_serialization=True))")


def device_keys(cfg: DictConfig) -> dict[str, str]:
    """Every `device` key in the config (dotted key -> value)."""
    found: dict[str, str] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "device" and isinstance(v, str):
                    found[f"{prefix}{k}"] = v
                else:
                    walk(v, f"{prefix}{k}.")

    # a job's config also holds the `hydra` node, whose interpolations resolve only in a job
    walk({k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k]) else cfg[k]
          for k in cfg if k != "hydra"}, "")
    return found


def check_devices(cfg: DictConfig) -> None:
    for key, device in device_keys(cfg).items():
        if device in ("auto", "cpu"):
            continue
        if device != "cuda" and not (device.startswith("cuda:") and device[5:].isdigit()):
            raise bad_value(key, device, "not a device", f"set {key} to auto, cpu, cuda or cuda:N")
        import torch  # only when a GPU is asked for: torch takes seconds to import

        if not torch.cuda.is_available():
            raise bad_value(key, device, "this machine has no CUDA device",
                              f"set {key}=auto (CUDA when present, else the CPU) or {key}=cpu")
        index = int(device[5:]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise bad_value(key, device, f"this machine has {torch.cuda.device_count()} CUDA device(s)",
                              f"set {key}=cuda:0 .. cuda:{torch.cuda.device_count() - 1}")


def exit_on_config_error(check: Callable[[], Any]) -> Any:
    """Run `check`; on ConfigError print its one line to stderr and exit 2 (no traceback unless
    HYDRA_FULL_ERROR=1)."""
    try:
        return check()
    except ConfigError as error:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"navllm: config error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
