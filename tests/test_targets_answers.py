"""Target arithmetic (paper Sec. 3.3) and the answer sentence format / parser."""
import numpy as np
import pytest

from navllm.models.answers import (FALLBACK_ACTION, follows_template, format_action, format_distribution,
                                   parse_action, parse_answers, parse_distribution, round_hundredths)
from navllm.models.targets import check_mix_weight, mix_targets

P_SOTA = np.array([[0.05, 0.40, 0.25, 0.20, 0.05, 0.05]])


def test_collision_zeroes_turn_right_and_renormalises():
    # demonstrated move_forward (1); turn right (3) would collide
    mask = np.zeros((1, 6), bool)
    mask[0, 3] = True
    p = mix_targets(P_SOTA, [1], mask, 0.8)
    mix = np.array([0.04, 0.52, 0.20, 0.16, 0.04, 0.04])     # 0.8 P_SOTA + 0.2 onehot(1)
    expected = np.where(mask[0], 0, mix) / (1 - 0.16)
    np.testing.assert_allclose(p[0], expected)
    assert p[0, 3] == 0 and abs(p.sum() - 1) < 1e-12
    assert format_distribution(p[0]) == (
        "Stop with probability 0.05, move forward with probability 0.62, turn left with probability 0.24, "
        "turn right with probability 0.00, look up with probability 0.05, and look down with probability 0.04")


def test_mix_weights_zero_and_one():
    free = np.zeros((1, 6), bool)
    np.testing.assert_allclose(mix_targets(P_SOTA, [2], free, 0.0), np.eye(6)[[2]])
    np.testing.assert_allclose(mix_targets(P_SOTA, [2], free, 1.0), P_SOTA)
    # no collision check: the colliding action keeps its mass
    mask = np.zeros((1, 6), bool)
    mask[0, 1] = True
    np.testing.assert_allclose(mix_targets(P_SOTA, [1], mask, 0.8, collision_check=False)[0],
                               0.8 * P_SOTA[0] + 0.2 * np.eye(6)[1])


@pytest.mark.parametrize("w", [-0.1, 1.5, float("nan"), "abc"])
def test_invalid_mix_weight_names_the_key(w):
    with pytest.raises(ValueError, match="model.mix_weight"):
        check_mix_weight(w)
    with pytest.raises(ValueError, match="model.mix_weight"):
        mix_targets(P_SOTA, [1], np.zeros((1, 6), bool), w)


def test_everything_zeroed_falls_back_to_uniform_over_safe_actions():
    # w = 0 and the demonstrated forward step collides: all the mass was on a colliding action
    mask = np.zeros((1, 6), bool)
    mask[0, 1] = True
    p = mix_targets(P_SOTA, [1], mask, 0.0)
    np.testing.assert_allclose(p[0], np.where(mask[0], 0, 1 / 5))
    # all six colliding (impossible in Habitat): keep the mix
    p = mix_targets(P_SOTA, [1], np.ones((1, 6), bool), 0.0)
    np.testing.assert_allclose(p[0], np.eye(6)[1])


def test_rounding_sums_to_one_and_keeps_zeros():
    for seed in range(50):
        p = np.random.default_rng(seed).dirichlet(np.full(6, 0.3))
        p[seed % 6] = 0
        cents = round_hundredths(p)
        assert cents.sum() == 100 and cents[seed % 6] == 0
    assert format_distribution([0.03, 0.44, 0.28, 0.21, 0.03, 0.01]) == (
        "Stop with probability 0.03, move forward with probability 0.44, turn left with probability 0.28, "
        "turn right with probability 0.21, look up with probability 0.03, and look down with probability 0.01")


def test_parser_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.dirichlet(np.ones(6))
        text = format_distribution(p)
        assert follows_template(text)
        np.testing.assert_allclose(parse_distribution(text), round_hundredths(p) / 100, atol=1e-12)
    for a in range(6):
        assert parse_action(format_action(a)) == a


def test_parser_tolerates_spacing_and_case():
    text = "stop with probability 0 . 1 0, Move Forward with probability 0.50, turn left with probability .2, " \
           "turn right with probability 0.1, look up with probability 0.05, and look down with probability 0.05"
    np.testing.assert_allclose(parse_distribution(text), [0.1, 0.5, 0.2, 0.1, 0.05, 0.05])
    assert parse_action("  I would Turn_Left here") == 2


def test_malformed_answers_fall_back_and_are_counted():
    good = format_distribution([0.1, 0.6, 0.1, 0.1, 0.05, 0.05])
    bad = ["", "move forward with probability 0.9",            # clauses missing
           good.replace("0.60", "x.yz"),                       # not a number
           format_distribution([1, 0, 0, 0, 0, 0]).replace("1.00", "0.00")]  # all zero
    suggestion = np.tile([0.2, 0.1, 0.5, 0.1, 0.05, 0.05], (len(bad) + 1, 1))
    out = parse_answers(bad + [good], "distribution", suggestion)
    assert out.failures == len(bad) and out.failed.tolist() == [True] * len(bad) + [False]
    assert (out.actions[:len(bad)] == 2).all() and out.actions[-1] == 1
    out = parse_answers(bad, "distribution", None)           # no suggestion: move forward
    assert (out.actions == FALLBACK_ACTION).all()
    out = parse_answers(["fly away", "turn right"], "action")
    assert out.failures == 1 and out.actions.tolist() == [FALLBACK_ACTION, 3]


def test_ties_go_to_the_suggestion_then_to_the_lowest_action_that_is_not_stop():
    from navllm.models.answers import choose_action, choose_actions
    from navllm.sim.actions import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

    tie = np.array([0.4, 0.4, 0.0, 0.2, 0.0, 0.0])                       # stop and move forward
    assert choose_action(tie) == MOVE_FORWARD                             # argmax would stop
    assert choose_action(tie, [0.5, 0.3, 0.1, 0.1, 0.0, 0.0]) == STOP     # the suggestion prefers stop
    assert choose_action([0.0, 0.3, 0.3, 0.3, 0.1, 0.0], [0.1, 0.2, 0.2, 0.4, 0.1, 0.0]) == TURN_RIGHT
    assert choose_action([0.0, 0.3, 0.3, 0.3, 0.1, 0.0], [0.4, 0.2, 0.2, 0.1, 0.1, 0.0]) == MOVE_FORWARD
    assert choose_action([0.6, 0.4, 0.0, 0.0, 0.0, 0.0]) == STOP         # stop strictly first
    assert choose_action([0.2, 0.2, 0.2, 0.2, 0.2, 0.0], np.full(6, 1 / 6)) == MOVE_FORWARD
    assert choose_actions(np.array([tie, tie]), np.array([[0.5, 0.3, 0, 0.2, 0, 0], [0, 0.1, 0.9, 0, 0, 0]])).tolist() \
        == [STOP, MOVE_FORWARD]
    # the parsed answer follows the rule (a two-decimal sentence ties often)
    parsed = parse_answers([format_distribution([0.3, 0.3, 0.3, 0.1, 0.0, 0.0])] * 2, "distribution",
                           np.array([[0.2, 0.2, 0.5, 0.1, 0.0, 0.0], [0.3, 0.2, 0.2, 0.3, 0.0, 0.0]]))
    assert parsed.actions.tolist() == [TURN_LEFT, STOP]


def test_direct_targets_are_the_demonstrated_action_after_the_collision_check():
    from navllm.models.targets import direct_targets

    p_sota = np.array([[0.1, 0.6, 0.1, 0.1, 0.05, 0.05]] * 3)   # the collector prefers forward
    actions = np.array([0, 1, 2])                               # stop, forward (blocked), turn left
    mask = np.zeros((3, 6), bool)
    mask[1, 1] = True
    # the pressed forward becomes the collector's best free action; its tie (stop / turns at
    # 0.1) goes by answers.choose_action's rule, never to STOP
    assert direct_targets(p_sota, actions, mask, 0.8, True, "demo").tolist() == [0, 2, 2]
    assert direct_targets(p_sota, actions, mask, 0.8, False, "demo").tolist() == [0, 1, 2]
    # the old target: 0.8 of the collector outweighs the demo's stop and turn
    assert direct_targets(p_sota, actions, mask, 0.8, True, "mix_argmax").tolist()[0::2] == [1, 1]
    with pytest.raises(ValueError, match="model.direct_target"):
        direct_targets(p_sota, actions, mask, 0.8, True, "argmax")


def test_collision_check_changed_counts_the_targets_it_changed():
    import torch
    from navllm.training.finetune import collision_check_changed

    ex = {"p_sota": torch.tensor([[0.1, 0.6, 0.1, 0.1, 0.05, 0.05]] * 4, dtype=torch.float64),
          "actions": torch.tensor([1, 1, 2, 0]), "collision_mask": torch.zeros(4, 6, dtype=torch.bool)}
    ex["collision_mask"][0, 1] = True                           # one step faces an obstacle
    idx = torch.arange(4)
    for output in ("distribution", "action"):
        assert collision_check_changed(ex, idx, 0.8, True, output, "demo") == 0.25
        assert collision_check_changed(ex, idx, 0.8, False, output, "demo") == 0.0
