"""NavLLM fine-tuning draws its examples only from the demos' training steps (train_mask) and
resumes from its checkpoint with the weights of an uninterrupted run."""
import numpy as np
import pytest
import torch
from transformers.utils import logging

from navllm.config import base_config, base_values
from navllm.models.llm import build_tiny_llm, load_llm
from navllm.models.navllm_model import NavLLM
from navllm.checkpoints import latest_checkpoint, load_weights
from navllm.training.finetune import finetune

logging.disable_progress_bar()
logging.set_verbosity_error()
TINY = {"name": "tiny", "seed": 0, "vocab_size": 400, "hidden_size": 64, "intermediate_size": 128, "num_layers": 2,
        "num_heads": 4, "corpus_size": 100, "pretrain": {"steps": 0}}
FT = base_values("training.finetune", iterations=30, batch_size=6, lr=1e-3, warmup=5, checkpoint_every=1000, log_every=10)
MODEL = {"mix_weight": 0.8, "collision_check": True}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    llm_dir = build_tiny_llm(tmp_path_factory.mktemp("llm") / "tiny", TINY, log=None)
    llm, tok = load_llm({**TINY, "path": str(llm_dir), "trainable": "all"})
    return NavLLM({"history": "none", "seed": 0}, llm, tok, obs_dim=8)


def examples(train_mask: np.ndarray) -> dict[str, torch.Tensor]:
    """Random examples whose masked steps carry NaN features: drawing one makes the weights NaN."""
    n = len(train_mask)
    rng = np.random.default_rng(0)
    obs = torch.randn(n, 32, 8)
    obs[~torch.as_tensor(train_mask)] = float("nan")
    return {"goal": torch.as_tensor(rng.integers(0, 6, n)), "obs_features": obs,
            "p_sota": torch.as_tensor(rng.dirichlet(np.ones(6), n)), "actions": torch.as_tensor(rng.integers(0, 6, n)),
            "collision_mask": torch.zeros(n, 6, dtype=torch.bool), "train_mask": torch.as_tensor(train_mask)}


def test_finetune_never_draws_a_masked_step(model, tmp_path):
    mask = np.arange(40) % 2 == 0  # half the steps are perturbations (180 draws would hit one)
    final = finetune(model, examples(mask), FT, MODEL, tmp_path, progress=False)
    assert final.exists()
    assert all(torch.isfinite(p).all() for p in model.trainable_parameters())


def test_finetune_without_targets_says_why(model, tmp_path):
    with pytest.raises(ValueError, match="train_mask"):
        finetune(model, examples(np.zeros(10, bool)), FT, MODEL, tmp_path, progress=False)


class Interrupt(Exception):
    pass


def test_finetune_resumes_after_interruption_with_the_same_weights(model, tmp_path):
    ex = examples(np.ones(40, bool))
    cfg = {**FT, "checkpoint_every": 10}
    start = {k: v.clone() for k, v in model.trainable_state_dict().items()}

    def as_built(model):  # the weights and paraphrase RNG of a model built afresh in a new process
        model.load_trainable(start)
        model.rng = np.random.default_rng(0)
        return model

    straight = load_weights(finetune(as_built(model), ex, cfg, MODEL, tmp_path / "straight", progress=False))

    def crash_at_20(name, value, step):
        if step == 20:
            raise Interrupt
    with pytest.raises(Interrupt):
        finetune(as_built(model), ex, cfg, MODEL, tmp_path / "cut", log_metric=crash_at_20, progress=False)
    assert latest_checkpoint(tmp_path / "cut").name == "checkpoint_00000020.safetensors"
    resumed = load_weights(finetune(as_built(model), ex, cfg, MODEL, tmp_path / "cut", progress=False))
    assert straight.keys() == resumed.keys()
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)
    assert latest_checkpoint(tmp_path / "cut") is None  # deleted once the final file is written


def test_inflection_sampling_weights_each_action_change_by_the_inverse_rate():
    from navllm.training.finetune import draw_weights

    # two episodes: [fwd, fwd, left, stop] and [fwd, fwd, fwd, fwd]; prev_actions are encoded
    actions = torch.tensor([1, 1, 2, 0, 1, 1, 1, 1])
    prev = torch.tensor([0, 2, 2, 3, 0, 2, 2, 2])
    ex = {"actions": actions, "prev_actions": prev}
    pool = torch.arange(8)
    assert draw_weights(ex, pool, "uniform") is None
    w = draw_weights(ex, pool, "inflection")
    # 2 inflections (left, stop) in 8 steps: c = 4; an episode's first step is never one
    assert w.tolist() == [1, 1, 4, 4, 1, 1, 1, 1]
    w_pool = draw_weights(ex, torch.tensor([0, 1, 3]), "inflection")  # rate over the pool drawn from
    assert w_pool.tolist() == [1, 1, 3]


def test_finetune_sampling_is_checked():

    with pytest.raises(ValueError, match="training.finetune.sampling"):
        base_config("training.finetune", sampling="balanced")


def test_budget_in_epochs_counts_every_pair_and_uniform_draws_each_once_per_epoch():
    from navllm.training.finetune import Draws, finetune_budget

    cfg = base_config("training.finetune", epochs=2.5, iterations=None, batch_size=6)
    budget = finetune_budget(cfg, 40)
    assert (budget.pairs_per_epoch, budget.iterations, budget.draws) == (40, 17, 102)  # ceil(2.5 * 40 / 6)
    paper = finetune_budget(base_config("training.finetune"), 960_000)  # the paper states iterations
    assert paper.iterations == 80_000 and paper.epochs == pytest.approx(0.5)
    pool = torch.arange(100, 140)
    draws = Draws(pool, None, 6, seed=3)
    first = torch.cat([draws(t) for t in range(budget.iterations)])
    for epoch in (first[:40], first[40:80]):  # every pair exactly once per epoch, in a new order
        assert sorted(epoch.tolist()) == pool.tolist()
    assert not torch.equal(first[:40], first[40:80])
    assert torch.equal(Draws(pool, None, 6, seed=3)(9), draws(9))  # a function of (seed, t) alone


def test_budget_and_sampling_options_are_checked():
    from navllm.training.finetune import draw_weights, finetune_budget

    assert finetune_budget(base_config("training.finetune", epochs=1.0, iterations=12), 40).iterations == 12  # a count wins
    with pytest.raises(ValueError, match="both null: set a budget"):
        base_config("training.finetune", epochs=None, iterations=None)
    with pytest.raises(ValueError, match="training.finetune.epochs=0"):
        base_config("training.finetune", epochs=0, iterations=None)
    ex = {"actions": torch.tensor([1, 0, 2, 0])}
    assert draw_weights(ex, torch.arange(4), "stop_oversample", 5.0).tolist() == [1, 5, 1, 5]


def test_heldout_curve_is_logged_per_pairs_seen_with_the_shuffle(model, tmp_path):
    import json

    from navllm.training.finetune import HELDOUT_FILE
    from navllm.training.heldout import HeldOut

    logged = []
    cfg = {**FT, "iterations": 12, "heldout_every": 5}
    finetune(model, examples(np.ones(40, bool)), cfg, MODEL, tmp_path, progress=False,
             heldout=HeldOut(examples(np.ones(16, bool)), MODEL, pairs=8), log_metric=lambda *a: logged.append(a))
    steps = sorted({s for name, _, s in logged if name == "heldout/nll"})
    assert steps == [0, 30, 60, 72]  # iterations 0, 5, 10 and the end, x = pairs seen (6 per iteration)
    names = {name for name, _, _ in logged}
    assert {"heldout/accuracy", "heldout/follow_rate", "heldout/blocked_forward_rate",
            "finetune/pairs_per_epoch", "shuffle/obs/changed", "shuffle/obs/nll_rise"} <= names
    assert all(0 <= v <= 1 for name, v, _ in logged if name in ("heldout/accuracy", "heldout/follow_rate"))
    saved = json.loads((tmp_path / HELDOUT_FILE).read_text())
    assert saved["pairs"] == 8 and set(saved["shuffle"]) == {"obs/changed", "obs/nll_rise"}  # no history tokens


def test_heldout_sample_holds_the_stop_steps():
    from navllm.training.heldout import stop_steps_first

    pool = torch.arange(100)
    few = stop_steps_first(pool, pool % 40 == 0, 10, seed=0)  # stop steps 0, 40, 80
    assert len(few) == 10 and {0, 40, 80} <= set(few.tolist()) and torch.equal(few, few.sort().values)
    many = stop_steps_first(pool, pool % 2 == 0, 10, seed=0)  # 50 stop steps: half the sample
    assert len(many) == 10 and int((many % 2 == 0).sum()) == 5
    assert torch.equal(many, stop_steps_first(pool, pool % 2 == 0, 10, seed=0))  # a function of the seed
