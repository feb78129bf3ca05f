"""The `demos` config's schemas: one per file of conf/demos/ (their keys differ: only human_like
has perturbations), each the types of its file, whose values are the defaults. The ranges are
the demonstrators' own (`ExplorerParams`, `Imperfection`, `Perturbation`), which each schema's
`__post_init__` runs through `explorer_params`, so a bad value fails before any stage."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from omegaconf import MISSING


@dataclass
class DemosConfig:
    """The keys every demonstrator has."""

    KEY = "demos"

    source: str = MISSING
    seed: int = MISSING
    splits: list[str] = MISSING
    num_workers: int = MISSING
    drop_failures: bool = MISSING
    initial_spin_turns: int = MISSING
    turn_threshold_deg: float = MISSING
    waypoint_lookahead: float = MISSING
    frontier_min_cells: int = MISSING
    frontier_min_distance: float = MISSING
    frontier_reached_distance: float = MISSING
    frontier_choice: str = MISSING
    promising_size_weight: float = MISSING
    promising_heading_weight: float = MISSING
    goal_margin: float = MISSING

    def __post_init__(self) -> None:
        from navllm.demos.generate import explorer_params

        if self.num_workers < 1:
            raise ValueError(f"demos.num_workers={self.num_workers}: must be >= 1; set demos.num_workers=1")
        explorer_params(dataclasses.asdict(self))


@dataclass
class ImperfectionConfig:
    extra_look_around_prob: float = MISSING
    extra_look_around_turns: list[int] = MISSING
    hesitation_prob: float = MISSING
    look_pair_prob: float = MISSING
    detour_prob: float = MISSING


@dataclass
class HumanImperfectionConfig(ImperfectionConfig):
    press_blocked_prob: float = MISSING
    max_presses: int = MISSING


@dataclass
class PerturbationConfig:
    prob: float = MISSING
    bump_prob: float = MISSING
    max_turns: int = MISSING
    max_forwards: int = MISSING
    max_bumps: int = MISSING
    overshoot_prob: float = MISSING
    max_overshoot: int = MISSING
    min_step: int = MISSING
    train_on_perturbations: bool = MISSING


@dataclass
class ShortestPathDemosConfig(DemosConfig):
    """conf/demos/shortest_path.yaml."""

    replan_every: int = MISSING
    imperfection: ImperfectionConfig = MISSING


@dataclass
class FrontierDemosConfig(DemosConfig):
    """conf/demos/frontier.yaml."""

    replan_every: int = MISSING
    recovery_spin_turns: int = MISSING
    imperfection: ImperfectionConfig = MISSING


@dataclass
class HumanLikeDemosConfig(DemosConfig):
    """conf/demos/human_like.yaml."""

    stop_inside: bool = MISSING
    settle_steps: int = MISSING
    replan_every: int = MISSING
    recovery_spin_turns: int = MISSING
    imperfection: HumanImperfectionConfig = MISSING
    perturbation: PerturbationConfig = MISSING
