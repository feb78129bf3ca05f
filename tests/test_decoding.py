"""Constrained decoding: exact against references, equal to greedy generate on a trained tiny model;
NavLLM forward / act for every history source and output form."""
import numpy as np
import pytest
import torch
from transformers.utils import logging

from navllm.models.answers import format_distribution, parse_answers
from navllm.models.decoding import (AnswerTemplate, PrefixCache, answer_length, decode_distribution,
                                    digit_distributions, expected_hundredths, generate_answers, score_actions)
from navllm.models.llm import build_tiny_llm, load_llm
from navllm.models.navllm_model import NavLLM, ObsWindow, load_trainable, save_trainable
from navllm.models.prompt import splice

logging.disable_progress_bar()
logging.set_verbosity_error()
TINY = {"name": "tiny", "seed": 0, "vocab_size": 400, "hidden_size": 64, "intermediate_size": 128, "num_layers": 2,
        "num_heads": 4, "corpus_size": 100, "pretrain": {"steps": 0}}
QF = {"hidden_size": 16, "num_layers": 1, "num_heads": 2, "intermediate_size": 32}
GOAL_TARGETS = np.array([[0.05, 0.60, 0.15, 0.10, 0.05, 0.05], [0.10, 0.10, 0.55, 0.15, 0.05, 0.05],
                         [0.02, 0.18, 0.10, 0.66, 0.02, 0.02], [0.70, 0.10, 0.05, 0.05, 0.05, 0.05],
                         [0.05, 0.05, 0.10, 0.10, 0.62, 0.08], [0.04, 0.16, 0.10, 0.10, 0.03, 0.57]])


@pytest.fixture(scope="module")
def llm_dir(tmp_path_factory):
    torch.set_num_threads(1)
    return build_tiny_llm(tmp_path_factory.mktemp("llm") / "tiny", TINY, log=None)


GOAL_VIEWS = np.random.default_rng(123).standard_normal((6, 32, 8))  # what each goal "looks like"


def goal_batch(rng, n, obs_dim=8):
    goals = rng.integers(0, 6, n)
    obs = GOAL_VIEWS[goals][..., :obs_dim] + 0.1 * rng.standard_normal((n, 32, obs_dim))
    return {"goal": goals, "obs_features": torch.as_tensor(obs, dtype=torch.float32), "target_probs": GOAL_TARGETS[goals]}


@pytest.fixture(scope="module")
def trained(llm_dir):
    """A tiny NavLLM (no history) trained until greedy generation writes each goal's distribution."""
    torch.manual_seed(0)
    llm, tok = load_llm({**TINY, "path": str(llm_dir), "trainable": "all"})
    model = NavLLM({"history": "none", "seed": 0}, llm, tok, obs_dim=8)
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=5e-3)
    rng = np.random.default_rng(0)
    model.train()
    for step in range(120):
        loss = model(goal_batch(rng, 12))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


def reference_digits(model, sp, template):
    """Greedy digits with the template forced, recomputing the whole sequence at every digit (no cache)."""
    embed = model.llm.get_input_embeddings()
    B = sp.inputs_embeds.shape[0]
    answers = [list(template.pieces[0]) for _ in range(B)]
    digits = []
    for k in range(template.n_digits):
        ids = torch.tensor(answers)
        x = torch.cat([sp.inputs_embeds, embed(ids)], 1)
        mask = torch.cat([sp.attention_mask, torch.ones_like(ids)], 1)
        pos = (mask.cumsum(-1) - 1).clamp(min=0) * mask
        with torch.no_grad():
            logits = model.llm(inputs_embeds=x, attention_mask=mask, position_ids=pos).logits[:, -1]
        d = logits[:, template.digit_ids].argmax(-1)
        digits.append(d)
        for b in range(B):
            answers[b] += [template.digit_ids[int(d[b])]] + template.pieces[k + 1]
    return torch.stack(digits, 1)


def test_template_encoding_matches_tokenizer(llm_dir):
    _, tok = load_llm({**TINY, "path": str(llm_dir)})
    template = AnswerTemplate(tok)
    text = format_distribution([0.03, 0.44, 0.28, 0.21, 0.03, 0.01])
    ids = template.encode_text(text)
    assert ids[-1] == tok.eos_token_id and tok.decode(ids, skip_special_tokens=True) == text
    assert ids[:-1] == tok(text, add_special_tokens=False)["input_ids"]
    assert len(template.digit_positions) == 18 and answer_length(template) == len(ids)


@pytest.mark.parametrize("proposal", [None, "suggested"])
def test_constrained_digits_equal_uncached_reference_on_untrained_model(llm_dir, proposal):
    torch.manual_seed(1)
    llm, tok = load_llm({**TINY, "path": str(llm_dir)})
    model = NavLLM({"history": "collector", "history_qformer": QF}, llm, tok, obs_dim=8, history_dim=12)
    rng = np.random.default_rng(1)
    sugg = rng.dirichlet(np.ones(6), 5)
    batch = {"goal": rng.integers(0, 6, 5), "obs_features": torch.randn(5, 32, 8), "history_features": torch.randn(5, 12),
             "suggested_probs": sugg}
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
    prop = None if proposal is None else np.stack([np.round(p * 100).astype(int) for p in sugg])
    res = decode_distribution(llm, sp.inputs_embeds, sp.attention_mask, model.template, prop)
    assert torch.equal(res["digits"], reference_digits(model, sp, model.template))
    assert res["forwards"] <= 18


def test_constrained_equals_greedy_generate_on_trained_model(trained):
    model = trained
    batch = goal_batch(np.random.default_rng(5), 12)
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
    texts = generate_answers(model.llm, model.tokenizer, sp.inputs_embeds, sp.attention_mask,
                             answer_length(model.template) + 2)
    res = decode_distribution(model.llm, sp.inputs_embeds, sp.attention_mask, model.template)
    cons = [model.tokenizer.decode(ids, skip_special_tokens=True) for ids in res["ids"]]
    assert texts == cons                                        # generate followed the template
    naive, fast = parse_answers(texts, "distribution"), parse_answers(cons, "distribution")
    assert naive.failures == 0 and (naive.actions == fast.actions).all()
    assert (fast.actions == GOAL_TARGETS[batch["goal"]].argmax(1)).mean() >= 0.75   # it learned the goals
    assert res["forwards"] < 18
    out_c, out_g = model.act(batch), model.act(batch, "generate")
    assert (out_c.actions == out_g.actions).all() and out_c.texts == out_g.texts and out_c.parse_failures == 0


def test_expected_decoding_reads_the_digit_distributions_under_the_greedy_digits(trained):
    model = trained
    batch = goal_batch(np.random.default_rng(6), 8)
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
    greedy = decode_distribution(model.llm, sp.inputs_embeds, sp.attention_mask, model.template)
    probs = digit_distributions(model.llm, sp.inputs_embeds, sp.attention_mask, model.template, greedy["digits"])
    assert probs.shape == (8, 18, 10) and torch.allclose(probs.sum(-1), torch.ones(8, 18))
    assert torch.equal(probs.argmax(-1), greedy["digits"])  # greedy = each position's argmax, given the ones before
    hundredths = expected_hundredths(probs)
    means = (probs * torch.arange(10.0)).sum(-1).view(8, 6, 3)
    assert torch.allclose(hundredths, means[..., 0] * 100 + means[..., 1] * 10 + means[..., 2])
    out, out_greedy = model.act(batch, "expected", rows=4), model.act(batch, rows=4)
    expected = hundredths.double().numpy()
    # printed in hundredths summing to 1.00 (largest remainder: each within 0.01 of its share)
    assert np.allclose(out.probs, expected / expected.sum(1, keepdims=True), atol=0.0101)
    assert (out.cents == out_greedy.cents).all() and out.digit_probs.shape == (8, 18, 10)
    assert (out.actions == out.probs.argmax(1)).all()


def test_training_loss_is_the_llms_causal_lm_loss_on_the_answer(trained):
    model = trained
    batch = {**goal_batch(np.random.default_rng(7), 6), "paraphrase": np.arange(6) % 3}
    with torch.no_grad():
        sp = model.splice(batch, model.answer_ids(batch), "right", training=True)
        reference = model.llm(inputs_embeds=sp.inputs_embeds, attention_mask=sp.attention_mask,
                              position_ids=sp.position_ids, labels=sp.labels).loss
        assert float(model(batch)) == pytest.approx(float(reference), rel=1e-5)


def test_prefix_cache_gives_the_uncached_answers(llm_dir):
    torch.manual_seed(3)
    llm, tok = load_llm({**TINY, "path": str(llm_dir)})
    model = NavLLM({"history": "collector", "history_qformer": QF}, llm, tok, obs_dim=8, history_dim=12)
    rng = np.random.default_rng(3)
    goals = np.array([0, 5, 1, 5, 2, 3, 4])             # tv_monitor's prefix is longer than chair's
    sugg = rng.dirichlet(np.ones(6), len(goals))
    batch = {"goal": goals, "obs_features": torch.randn(len(goals), 32, 8),
             "history_features": torch.randn(len(goals), 12), "suggested_probs": sugg}
    embed = llm.get_input_embeddings()
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
        # made-up prompts whose prefixes end at different columns: some rows get nothing cached
        odd = splice(tok, embed, ["a <ImageHere> b", "a much longer lead in <ImageHere> b", "c <ImageHere> b c d e"],
                     {"image": torch.randn(3, 32, llm.config.hidden_size)}, None, "left")
    assert len({len(p) for p in sp.text_prefixes}) > 1
    for s_ in (sp, odd):
        cache = PrefixCache(llm)
        _, K = cache.batch(s_.text_prefixes, s_.attention_mask)
        assert K > 0
        plain = decode_distribution(llm, s_.inputs_embeds, s_.attention_mask, model.template)
        cached = decode_distribution(llm, s_.inputs_embeds, s_.attention_mask, model.template, None, cache,
                                     s_.text_prefixes)
        assert torch.equal(plain["digits"], cached["digits"])
        with torch.no_grad():
            a = score_actions(llm, s_.inputs_embeds, s_.attention_mask, model.template)
            b = score_actions(llm, s_.inputs_embeds, s_.attention_mask, model.template, cache, s_.text_prefixes)
        assert torch.allclose(a, b, atol=1e-4)
    model.act(batch)
    assert len(model.prefix_cache.entries) == len(set(goals.tolist()))   # one prefix per goal, computed once
    model.train()
    assert not model.prefix_cache.entries                            # training changes the weights: cleared


def test_score_actions_is_exact(llm_dir):
    torch.manual_seed(2)
    llm, tok = load_llm({**TINY, "path": str(llm_dir)})
    model = NavLLM({"history": "none", "output": "action"}, llm, tok, obs_dim=8)
    batch = goal_batch(np.random.default_rng(2), 3)
    with torch.no_grad():
        sp = model.splice(batch, None, "left")
        scores = score_actions(llm, sp.inputs_embeds, sp.attention_mask, model.template)
        embed = llm.get_input_embeddings()
        for k, cand in enumerate(model.template.action_ids):    # brute force: one full forward per phrase
            ids = torch.tensor([cand] * 3)
            x = torch.cat([sp.inputs_embeds, embed(ids)], 1)
            mask = torch.cat([sp.attention_mask, torch.ones_like(ids)], 1)
            pos = (mask.cumsum(-1) - 1).clamp(min=0) * mask
            logp = llm(inputs_embeds=x, attention_mask=mask, position_ids=pos).logits.log_softmax(-1)
            L = sp.inputs_embeds.shape[1]
            ref = logp[:, L - 1:-1].gather(-1, ids[..., None])[..., 0].sum(-1)
            assert torch.allclose(scores[:, k], ref, atol=1e-4)
    out = model.act(batch)
    assert (out.actions == scores.argmax(-1).numpy()).all() and out.parse_failures == 0
    assert np.allclose(out.probs.sum(1), 1)


def test_direct_action_training_loss_and_answers(llm_dir):
    llm, tok = load_llm({**TINY, "path": str(llm_dir), "trainable": "lora"})
    model = NavLLM({"history": "none", "output": "action"}, llm, tok, obs_dim=8)
    batch = goal_batch(np.random.default_rng(3), 4)
    ids = model.answer_ids(batch)
    assert [tok.decode(i, skip_special_tokens=True) for i in ids] == \
        [["stop", "move forward", "turn left", "turn right", "look up", "look down"][a]
         for a in GOAL_TARGETS[batch["goal"]].argmax(1)]
    loss = model(batch)
    loss.backward()
    assert torch.isfinite(loss) and model.obs_proj.weight.grad is not None
    assert any(p.grad is not None for n, p in model.llm.named_parameters() if "lora_" in n)


def test_history_sources_forward_act_and_checkpoint(llm_dir, tmp_path):
    llm, tok = load_llm({**TINY, "path": str(llm_dir)})
    rng = np.random.default_rng(4)
    B, W = 3, 15
    sugg = rng.dirichlet(np.ones(6), B)
    common = {"goal": rng.integers(0, 6, B), "obs_features": torch.randn(B, 32, 8), "target_probs": sugg}
    col = NavLLM({"history": "collector", "history_qformer": QF}, llm, tok, obs_dim=8, history_dim=12)
    b_col = {**common, "history_features": torch.randn(B, 12), "suggested_probs": sugg}
    window = ObsWindow(B + 1, W)  # slot 0 plays an episode that the others do not see
    envs = np.arange(1, B + 1)
    for t in range(6):
        if t == 2:
            for env in envs:
                window.start(env)
        wb = window.push(envs, torch.randn(B, 32, 8), rng.standard_normal((B, 2)), rng.standard_normal((B, 1)))
        window.record(envs, rng.integers(0, 6, B))
    assert wb["window_mask"].sum(1).tolist() == [4] * B and (wb["window_prev_action"][:, -4] == 0).all()
    assert not window.mask[0].any()
    con = NavLLM({"history": "consecutive_obs", "history_qformer": QF, "window": W}, llm, tok, obs_dim=8)
    b_con = {**common, **wb}
    for model, batch in ((col, b_col), (con, b_con)):
        loss = model(batch)
        loss.backward()
        assert torch.isfinite(loss) and model.hist_proj.queries.grad is not None
        assert not any(p.requires_grad for p in model.llm.parameters())   # llm.trainable=projections
        out = model.act(batch)
        assert out.actions.shape == (B,) and out.probs.shape == (B, 6)
    # consecutive_obs reads each past frame as model.consecutive_tokens_per_frame (4) tokens, not
    # one mean: the projector gets W * 4 tokens, a frame's 32 query features pooled in 4 groups
    seen = {}
    hook = con.hist_proj.register_forward_hook(lambda module, args, out: seen.update(tokens=args[0], mask=args[1]))
    with torch.no_grad():
        con.soft_tokens(b_con)
    hook.remove()
    frames = torch.as_tensor(b_con["window_features"])
    assert seen["tokens"].shape == (B, W * 4, 8 + 11 + 1 + 4) and seen["mask"].shape == (B, W * 4)
    torch.testing.assert_close(seen["tokens"][:, -4:, :8], frames[:, -1].view(B, 4, 8, 8).mean(2))
    assert seen["mask"].sum(1).tolist() == [4 * 4] * B  # 4 frames of this episode, 4 tokens each
    # history tokens from a sequence of collector features (B, T, Dh) with a mask
    seq = {**b_col, "history_features": torch.randn(B, 5, 12), "history_mask": torch.ones(B, 5)}
    assert col.soft_tokens(seq)["history"].shape == (B, 32, llm.config.hidden_size)
    save_trainable(col, tmp_path / "ft.safetensors")
    other = NavLLM({"history": "collector", "history_qformer": QF, "seed": 9}, llm, tok, obs_dim=8, history_dim=12)
    load_trainable(other, tmp_path / "ft.safetensors")
    assert torch.equal(other.obs_proj.weight, col.obs_proj.weight)
    with pytest.raises(ValueError, match="model.output"):
        NavLLM({"output": "text"}, llm, tok, obs_dim=8, history_dim=12)
