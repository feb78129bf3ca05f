"""The `sim` config: its schema (`SimConfig`, the types and ranges of conf/sim/default.yaml, whose
values are the defaults), and loading a profile's (conf/sim/default.yaml + conf/profile/<profile>.yaml)
with Hydra's compose API, for code that runs outside `python -m navllm.run` (tests, benchmarks,
gymnasium.make)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from omegaconf import MISSING, DictConfig, OmegaConf

from navllm.config_values import store_schema

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"


@dataclass
class EpisodeSamplingConfig:
    min_geodesic: float = MISSING
    out_of_view_fraction: float = MISSING
    max_tries: int = MISSING


@dataclass
class HomeConfig:
    rooms: list[int] = MISSING
    room_size: list[float] = MISSING
    wall_height: float = MISSING
    wall_thickness: float = MISSING
    door_width: float = MISSING
    distractors_per_room: list[int] = MISSING


@dataclass
class SplitConfig:
    scenes: int = MISSING
    seed_offset: int = MISSING
    episodes: int = MISSING


@dataclass
class SimConfig:
    """cfg.sim (conf/sim/default.yaml holds the values). That train, val and test exist and share
    no home is navllm.validate's (a rule across splits)."""

    KEY = "sim"

    image_size: list[int] = MISSING
    hfov_deg: float = MISSING
    sensor_height: float = MISSING
    agent_radius: float = MISSING
    forward_step: float = MISSING
    turn_deg: float = MISSING
    tilt_deg: float = MISSING
    depth_min: float = MISSING
    depth_max: float = MISSING
    max_steps: int = MISSING
    success_distance: float = MISSING
    view_point_radius: float = MISSING
    cell_size: float = MISSING
    episode_sampling: EpisodeSamplingConfig = MISSING
    home: HomeConfig = MISSING
    episodes_seed: int = MISSING
    splits: dict[str, SplitConfig] = MISSING

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ValueError(f"sim.max_steps={self.max_steps}: must be >= 1; set sim.max_steps=500 (Habitat's)")
        for name, split in self.splits.items():
            for key in ("scenes", "episodes"):
                if getattr(split, key) < 1:
                    raise ValueError(f"sim.splits.{name}.{key}={getattr(split, key)}: must be >= 1; "
                                     f"set sim.splits.{name}.{key}=1 or more")


def profiles() -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / "profile").glob("*.yaml"))


def load_sim_config(profile: str = "small", overrides=()) -> DictConfig:
    """The resolved `sim` config of `profile`. `overrides` are Hydra override strings, relative to
    `sim` ("image_size=[32,32]") or absolute ("sim.max_steps=100")."""
    if profile not in profiles():
        raise ValueError(f"unknown profile {profile!r}: expected one of {profiles()} (files in {CONF_DIR / 'profile'})")
    overrides = [o if o.startswith(("sim.", "+sim.", "~sim.")) else f"sim.{o}" for o in overrides]
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    store_schema("sim", "sim_schema", SimConfig)  # conf/sim/default.yaml merges it first
    cfg = None
    if not GlobalHydra.instance().is_initialized():
        try:
            with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
                cfg = compose(overrides=["+sim=default", f"+profile={profile}", *overrides])
        except Exception as e:  # e.g. a broken hydra_plugins package on sys.path breaks plugin discovery
            if "sim" in str(e) and "override" in str(e).lower():
                raise
            warnings.warn(f"Hydra compose failed ({type(e).__name__}: {e}); merging the yaml files directly")
    if cfg is None:  # inside a running Hydra app (or compose failed): the same merge, by hand
        values = OmegaConf.load(CONF_DIR / "sim" / "default.yaml")
        values.pop("defaults")  # its defaults list names the schema, merged here by hand too
        cfg = OmegaConf.merge({"sim": OmegaConf.structured(SimConfig)}, {"sim": values},
                              OmegaConf.load(CONF_DIR / "profile" / f"{profile}.yaml"),
                              OmegaConf.from_dotlist([o.lstrip("+") for o in overrides if not o.startswith("~")]))
    sim = cfg.sim
    OmegaConf.resolve(sim)
    return sim


def as_config(sim_cfg) -> DictConfig:
    """Accept a DictConfig or a plain dict (e.g. after pickling to a worker)."""
    return sim_cfg if isinstance(sim_cfg, DictConfig) else OmegaConf.create(sim_cfg)
