"""Fine-tuning targets (paper Sec. 3.3):

    P := CollisionCheckAndRenorm(w * P_SOTA + (1 - w) * P_gt)

P_SOTA is the history collector's action distribution at that step (softmax of the IL
policy's logits), P_gt the one-hot of the demonstrated action, the collision mask (T, 6)
comes from the demos (`collision_mask`: which actions would collide from the state before
the step); w = `model.mix_weight` (the paper: 0.8). With `collision_check` off (the
no_collision_check variant) nothing is zeroed.

Edge case, everything zeroed (all the mass sits on colliding actions): the target becomes
uniform over the non-colliding actions (the collision signal says those are the safe moves
and the mix has no preference among them); if all six actions collide -- impossible in
Habitat's action space, where turns and tilts never collide -- the un-zeroed mix is kept.
"""
from __future__ import annotations

import numpy as np

from navllm.models.answers import choose_actions
from navllm.sim.actions import NUM_ACTIONS


def check_mix_weight(w) -> float:
    try:
        w = float(w)
    except (TypeError, ValueError):
        raise ValueError(f"model.mix_weight={w!r} is not a number; set it in [0, 1] "
                         "(the paper uses 0.8: 0.8 * P_SOTA + 0.2 * P_gt)")
    if not 0.0 <= w <= 1.0 or not np.isfinite(w):
        raise ValueError(f"model.mix_weight={w} is outside [0, 1]; set it in [0, 1] "
                         "(the paper uses 0.8: 0.8 * P_SOTA + 0.2 * P_gt)")
    return w


def mix_targets(p_sota, actions, collision_mask=None, mix_weight: float = 0.8,
                collision_check: bool = True) -> np.ndarray:
    """Target distributions (T, 6) for T steps.

    p_sota: (T, 6) rows summing to 1; actions: (T,) demonstrated actions;
    collision_mask: (T, 6) bool (needed when collision_check is on)."""
    w = check_mix_weight(mix_weight)
    p_sota = np.asarray(p_sota, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.int64)
    if p_sota.ndim != 2 or p_sota.shape[1] != NUM_ACTIONS or actions.shape != (p_sota.shape[0],):
        raise ValueError(f"p_sota must be (T, {NUM_ACTIONS}) and actions (T,), got {p_sota.shape} "
                         f"and {actions.shape}")
    if ((actions < 0) | (actions >= NUM_ACTIONS)).any():
        raise ValueError(f"actions must be in 0..{NUM_ACTIONS - 1}, got {actions}")
    p_gt = np.eye(NUM_ACTIONS)[actions]
    mix = w * p_sota + (1.0 - w) * p_gt
    if not collision_check:
        return mix / mix.sum(axis=1, keepdims=True)
    if collision_mask is None:
        raise ValueError("collision_check is on but no collision_mask was given; pass the demos' "
                         "(T, 6) collision masks or set model.collision_check=false")
    blocked = np.asarray(collision_mask, dtype=bool)
    if blocked.shape != mix.shape:
        raise ValueError(f"collision_mask must be {mix.shape}, got {blocked.shape}")
    out = np.where(blocked, 0.0, mix)
    total = out.sum(axis=1, keepdims=True)
    for t in np.flatnonzero(total[:, 0] <= 0):
        free = ~blocked[t]
        out[t] = free / free.sum() if free.any() else mix[t]  # see the module docstring
    return out / out.sum(axis=1, keepdims=True)


DIRECT_TARGETS = ("demo", "mix_argmax")


def direct_targets(p_sota, actions, collision_mask=None, mix_weight: float = 0.8,
                   collision_check: bool = True, mode: str = "demo") -> np.ndarray:
    """The action a direct-action variant (`model.output=action`) learns at each of T steps.

    `demo` (the paper's direct_action: P_gt after the collision check): the demonstrated action,
    unless the collision check is on and it collides; then the most likely non-colliding action
    of the checked mix (P_gt is zeroed, so: of the collector's suggestion; ties by
    `answers.choose_actions`, never to STOP).
    `mix_argmax`: the argmax of the checked mix, `mix_targets(...)`, as the code did before;
    its argmax rarely lands on STOP at a demo's stop step (w = 0.8 of the mass is the
    collector's, which the one-hot's 0.2 must outweigh)."""
    if mode not in DIRECT_TARGETS:
        raise ValueError(f"model.direct_target={mode!r}; expected one of {DIRECT_TARGETS} "
                         "(demo: the demonstrated action after the collision check, the paper)")
    mix = mix_targets(p_sota, actions, collision_mask, mix_weight, collision_check)
    if mode == "mix_argmax":
        return mix.argmax(axis=1)
    actions = np.asarray(actions, dtype=np.int64)
    if not collision_check:
        return actions.copy()
    blocked = np.asarray(collision_mask, dtype=bool)[np.arange(len(actions)), actions]
    return np.where(blocked, choose_actions(mix, np.asarray(p_sota, dtype=np.float64)), actions)
