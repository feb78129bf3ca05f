"""Where the configs live, the schemas that type them, and composing them outside of `@hydra.main`.

The configs ship beside the package (`<repo>/conf`, with `sweeps/` linked in as the
`sweep` group), located from this file rather than the working directory, so every entry
point works from anywhere. `conf/<group>` mirrors `navllm/<subpackage>` (`conf/models/llm`
configures `navllm/models/llm.py`); `conf/profile` and `conf/variant` are experiment configs
that set keys anywhere.

Schemas (structured configs, as in habitat-lab): every config group has a dataclass beside the
code that reads it, e.g. `PPOConfig` in navllm/training/ppo.py. Its fields are MISSING: the YAML
file holds each value, once, with its comment; the dataclass gives the types and, in
`__post_init__`, the ranges. `register_schemas()` stores each one in Hydra's ConfigStore as
`<group>/<name>_schema`, and the YAML file merges it first through its defaults list:

    # conf/training/ppo.yaml
    # @package training.ppo
    defaults:
      - ppo_schema
      - _self_
    updates: 2000
    ...

so composing fails on an unknown key or a wrong type; `load_config` raises that as a one-line
ConfigError naming the key. `typed_configs(cfg)` builds every dataclass (so the ranges run),
which `navllm.run` does before any stage runs; `base_values` / `base_config` give a group's
YAML values to code outside a composed config.
"""
from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, ValidationError

from navllm.config_values import ConfigError, store_schema, to_dataclass

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
VARIANT_DIR = CONF_DIR / "variant"
PROFILES = ("tiny", "small", "paper")
# The model components' keys and the groups under conf/models/ that fill them: `models/llm=hf`
# picks conf/models/llm/hf.yaml for cfg.llm.
MODEL_GROUPS = {"policy": "models/policy", "model": "models/navllm", "llm": "models/llm",
                "obs_encoder": "models/obs_encoder", "prompt": "models/prompt", "semexp": "models/semexp",
                 "segmenter": "models/segmenter"}


def available_variants() -> list[str]:
    return sorted(p.stem for p in VARIANT_DIR.glob("*.yaml"))


def load_config(overrides: Sequence[str] = ()) -> DictConfig:
    """Compose the root config with Hydra overrides, e.g. ["+variant=il", "profile=tiny"]. A value
    of the wrong type or an unknown key raises navllm.validate.ConfigError, naming the key."""
    return _compose(overrides, return_hydra_config=False)


def load_hydra_config(overrides: Sequence[str] = ()) -> DictConfig:
    """`load_config` with the `hydra` node (e.g. hydra.launcher, for navllm.ablate)."""
    return _compose(overrides, return_hydra_config=True)


def _compose(overrides: Sequence[str], return_hydra_config: bool) -> DictConfig:
    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        try:
            return compose(config_name="config", overrides=list(overrides), return_hydra_config=return_hydra_config)
        except ConfigCompositionException as error:
            raise schema_error(error) or error


def schema_error(error: Exception) -> Exception | None:
    """The ConfigError for a composition that a schema refused (a value of the wrong type, a key it
    does not have), as one line naming the key and the fix; None for any other failure."""
    cause = error.__cause__
    key = getattr(cause, "full_key", None)
    schema = getattr(getattr(cause, "object_type", None), "__name__", "its schema")
    if not key:
        return None
    if isinstance(cause, ValidationError):
        problem = str(cause).splitlines()[0]
        wanted = re.search(r"converted to (\w+)|not a valid (\w+)", problem)
        kind = (wanted.group(1) or wanted.group(2)).lower() if wanted else "the schema's type"
        return ConfigError(key, f"{key}={cause.value!r}: {problem} ({schema}). Fix: set {key} to a value of "
                                f"type {kind}, as in the YAML file that sets it (conf/)")
    if isinstance(cause, (ConfigAttributeError, ConfigKeyError)):
        return ConfigError(key, f"{key}: no such key in {schema}. Fix: check its spelling against the "
                                f"YAML file that sets it (conf/), whose values list every key")
    return None


# --- schemas ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Schema:
    key: str          # where the component sits in the composed config: cfg.training.ppo
    group: str        # the config group of its YAML files: conf/training/
    dataclass: type   # the dataclass that types it
    file: str = ""    # the YAML file it types, where a group's files differ in keys (models/llm/tiny.yaml)
    open: bool = False  # the node takes keys beyond the dataclass's (Blip2EncoderConfig, TrackingConfig say why)

    @property
    def name(self) -> str:
        """Its name in the ConfigStore, which the YAML file's defaults list uses: ppo_schema."""
        return (self.file or self.key.rsplit(".", 1)[-1]) + "_schema"


def schemas() -> list[Schema]:
    """Every config group's schema. The dataclasses are imported here, not at the top of this
    module, so that composing a config imports them only when it is asked to."""
    from navllm.demos.config import FrontierDemosConfig, HumanLikeDemosConfig, ShortestPathDemosConfig
    from navllm.eval.config import EvalConfig
    from navllm.models.il_policy import PolicyConfig
    from navllm.models.llm import HFLLMConfig, TinyLLMConfig
    from navllm.models.navllm_model import NavLLMConfig
    from navllm.models.obs_encoder import Blip2EncoderConfig, SimEncoderConfig
    from navllm.models.prompt import PromptConfig
    from navllm.models.segmenter import SegmenterConfig
    from navllm.models.semexp import SemExpConfig
    from navllm.sim.config import SimConfig
    from navllm.tracking.config import TrackingConfig
    from navllm.training.align import AlignConfig
    from navllm.training.finetune import FinetuneConfig
    from navllm.training.il import ILTrainConfig
    from navllm.training.ppo import PPOConfig
    from navllm.training.rl_ft import RLFtConfig
    from navllm.training.semexp import SemExpTrainConfig
    from navllm.training.segmenter import SegmenterTrainConfig

    return [
        Schema("sim", "sim", SimConfig),                           # conf/sim/default.yaml
        Schema("demos", "demos", HumanLikeDemosConfig, file="human_like"),  # conf/demos/human_like.yaml
        Schema("demos", "demos", FrontierDemosConfig, file="frontier"),
        Schema("demos", "demos", ShortestPathDemosConfig, file="shortest_path"),
        Schema("policy", "models/policy", PolicyConfig),           # conf/models/policy/pirlnav.yaml
        Schema("model", "models/navllm", NavLLMConfig),            # conf/models/navllm/default.yaml
        Schema("llm", "models/llm", TinyLLMConfig, file="tiny"),   # conf/models/llm/tiny.yaml
        Schema("llm", "models/llm", HFLLMConfig, file="hf"),       # conf/models/llm/hf.yaml
        Schema("obs_encoder", "models/obs_encoder", SimEncoderConfig, file="sim_pretrained"),
        Schema("obs_encoder", "models/obs_encoder", Blip2EncoderConfig, file="blip2", open=True),
        Schema("prompt", "models/prompt", PromptConfig),           # conf/models/prompt/default.yaml
        Schema("semexp", "models/semexp", SemExpConfig),           # conf/models/semexp/default.yaml
        Schema("segmenter", "models/segmenter", SegmenterConfig),  # conf/models/segmenter/default.yaml
        Schema("training.il", "training", ILTrainConfig),          # conf/training/il.yaml
        Schema("training.finetune", "training", FinetuneConfig),   # conf/training/finetune.yaml
        Schema("training.align", "training", AlignConfig),         # conf/training/align.yaml
        Schema("training.ppo", "training", PPOConfig),             # conf/training/ppo.yaml
        Schema("training.rl_ft", "training", RLFtConfig),          # conf/training/rl_ft.yaml
        Schema("training.semexp", "training", SemExpTrainConfig),  # conf/training/semexp.yaml
        Schema("training.segmenter", "training", SegmenterTrainConfig),  # conf/training/segmenter.yaml
        Schema("eval", "eval", EvalConfig),                        # conf/eval/default.yaml
        Schema("tracking", "tracking", TrackingConfig, open=True),  # conf/tracking/default.yaml
        Schema("report", "report", ReportConfig),                  # conf/report/default.yaml
        Schema("ablate", "ablate", AblateConfig),                  # conf/ablate/default.yaml
    ]


def register_schemas() -> None:
    """Store every schema in Hydra's ConfigStore; call before composing. `load_config` does; so do
    the `@hydra.main` entry points (navllm.run, navllm.report)."""
    for schema in schemas():
        store_schema(schema.group, schema.name, functools.partial(_schema_node, schema))


def _schema_node(schema: Schema) -> DictConfig:
    """The node a YAML file merges in before its values: the dataclass's keys and types, every
    value MISSING, which a merge never writes over a value. So a schema that subclasses another
    (RLFtConfig of PPOConfig) can type a YAML file that extends the other's file (rl_ft.yaml:
    `defaults: [ppo@_here_, rl_ft_schema, _self_]`): it adds its own keys and its type and keeps
    the values ppo.yaml set. (It must come after ppo.yaml, as OmegaConf refuses to merge a
    PPOConfig onto an RLFtConfig.)"""
    node = OmegaConf.structured(schema.dataclass)
    if schema.open:
        OmegaConf.set_struct(node, False)
    return node


@functools.cache
def _base_config() -> DictConfig:
    return load_config(["~profile"])


def base_values(key: str, **changes: Any) -> dict:
    """cfg.<key> as conf/ gives it before any profile or variant (its YAML file's values, the
    defaults), resolved, with `changes` merged in (nested keys as nested dicts): what code outside
    a composed config builds a component from, e.g. a test's small policy."""
    node = OmegaConf.select(_base_config(), key)
    if node is None:
        raise KeyError(f"cfg.{key}: no such key in the composed config")
    return OmegaConf.to_container(OmegaConf.merge(OmegaConf.to_container(node, resolve=True), changes))


def base_config(key: str, **changes: Any) -> Any:
    """`base_values(key, **changes)` as its schema's dataclass (so range-checked): PPOConfig for
    "training.ppo", RewardConfig for "training.ppo.reward"."""
    return to_dataclass(OmegaConf.get_type(OmegaConf.select(_base_config(), key)), base_values(key, **changes))


# The schemas of the tools' own groups live here, not in navllm/ablate.py or navllm/report/: those
# import this module, which must not import them back.


@dataclass
class AblateConfig:
    """cfg.ablate's types (conf/ablate/default.yaml holds the values); navllm.ablate.check_jobs
    checks them against each other."""

    KEY = "ablate"

    jobs_order: list[str] = MISSING
    seeds: list[int] = MISSING
    round_homes: list[int] = MISSING
    jobs: int = MISSING
    sweep_trials: int = MISSING
    log_dir: str = MISSING
    report: bool = MISSING
    dry_run: bool = MISSING
    reuse_check: bool = MISSING


@dataclass
class ReportIdentityConfig:
    episodes: Optional[int] = MISSING
    max_steps: Optional[int] = MISSING
    val_episodes: Optional[int] = MISSING
    val_max_steps: Optional[int] = MISSING


@dataclass
class ReportConfig:
    """cfg.report's types and ranges (conf/report/default.yaml holds the values; null: taken from
    the profile's composed config or the MLflow store, navllm/report/store.py)."""

    KEY = "report"

    dir: str = MISSING
    bootstrap_resamples: int = MISSING
    bootstrap_seed: int = MISSING
    confidence: float = MISSING
    default_mix_weight: Optional[float] = MISSING
    identity: ReportIdentityConfig = MISSING
    world: Optional[str] = MISSING
    composed_runs_only: bool = MISSING
    log_to_mlflow: bool = MISSING

    def __post_init__(self) -> None:
        if self.bootstrap_resamples < 1:
            raise ValueError(f"report.bootstrap_resamples={self.bootstrap_resamples}: must be >= 1; "
                             "set report.bootstrap_resamples=10000")
        if not 0 < self.confidence < 1:
            raise ValueError(f"report.confidence={self.confidence}: must be in (0, 1); set report.confidence=0.95")


def check_model_groups(cfg: DictConfig) -> None:
    """`llm=hf`, the override of the days before conf/models/, is no longer a group choice: Hydra
    sets the key itself, replacing the whole cfg.llm by the string "hf". Refuse it, naming the fix."""
    for key, group in MODEL_GROUPS.items():
        value = cfg.get(key)
        if value is not None and not OmegaConf.is_dict(value):
            raise ValueError(f"{key}={value} replaced the whole cfg.{key} by {value!r}: choose its file with "
                             f"{group}={value} (conf/{group}/{value}.yaml)")


def typed_configs(cfg: DictConfig) -> dict[str, Any]:
    """Every config group of the composed `cfg`, built (so range-checked): key -> dataclass. A key
    whose files have several schemas (cfg.llm) is built as the one its file merged."""
    typed = {}
    for schema in schemas():
        node = OmegaConf.select(cfg, schema.key)
        if node is None:
            raise KeyError(f"cfg.{schema.key} is missing: conf/config.yaml's defaults list composes it "
                           f"from conf/{schema.group}/")
        if OmegaConf.get_type(node) is schema.dataclass:
            if schema.open:  # the keys it takes beyond the dataclass's are not its to check
                node = {f.name: node[f.name] for f in dataclasses.fields(schema.dataclass)}
            typed[schema.key] = to_dataclass(schema.dataclass, node)
    return typed
