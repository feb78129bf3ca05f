"""Prompt rendering and MiniGPT-4-style soft-token splicing."""
import numpy as np
import pytest
import torch

from navllm.models.prompt import HISTORY_BLOCKS, Prompter, splice, split_prompt

PAPER = ("Imagine you are a robot, and you are navigating to find <Goal>chair</Goal>. With current observation "
         "<Img><ImageHere></Img>, history tokens <History><HistoryHere></History>, and suggested actions "
         "probabilities <ActionProb>Stop with probability 0.03, move forward with probability 0.44, turn left with "
         "probability 0.28, turn right with probability 0.21, look up with probability 0.03, and look down with "
         "probability 0.01</ActionProb>, please plan out your following action.")


def test_paper_prompt_and_paraphrases():
    p = Prompter(None, "collector")
    assert len(p) >= 10
    text = p.render(0, [0.03, 0.44, 0.28, 0.21, 0.03, 0.01], 0)
    assert text == f"###Human: {PAPER} ###Assistant: "
    texts = {p.render(3, np.full(6, 1 / 6), i) for i in range(len(p))}
    assert len(texts) == len(p)
    for t in texts:
        assert all(tag in t for tag in ("<Goal>bed</Goal>", "<Img><ImageHere></Img>",
                                        "<History><HistoryHere></History>", "<ActionProb>Stop with"))


def test_history_sources_choose_blocks():
    c = Prompter(None, "consecutive_obs").render(5, None, 0)
    assert "<HistoryHere>" in c and "ActionProb" not in c and "tv monitor" in c
    n = Prompter(None, "none").render(1, None, 4)
    assert "<ImageHere>" in n and "History" not in n and "ActionProb" not in n
    with pytest.raises(ValueError, match="model.history"):
        Prompter(None, "gru")
    with pytest.raises(ValueError, match="probs"):
        Prompter(None, "collector").render(0, None, 0)


def test_paraphrase_sampling_is_seeded():
    p = Prompter(None, "collector")
    a = p.sample_index(np.random.default_rng(7), 50)
    b = p.sample_index(np.random.default_rng(7), 50)
    assert (a == b).all() and len(set(a.tolist())) > 5


class CharTokenizer:
    """A minimal tokenizer: one id per character (enough to check splicing arithmetic)."""
    bos_token_id = 1

    def __call__(self, text, add_special_tokens=False):
        return {"input_ids": [3 + (ord(c) % 90) for c in text]}


@pytest.mark.parametrize("side", ["right", "left"])
def test_soft_tokens_land_on_placeholders_and_prompt_labels_are_masked(side):
    torch.manual_seed(0)
    tok, embed = CharTokenizer(), torch.nn.Embedding(100, 8)
    prompts = ["ab <Img><ImageHere></Img> cd <History><HistoryHere></History> e",
               "a much longer prompt <Img><ImageHere></Img> x <History><HistoryHere></History>"]
    soft = {"image": torch.randn(2, 4, 8), "history": torch.randn(2, 3, 8)}
    answers = [[5, 6, 7], [8, 9]]
    sp = splice(tok, embed, prompts, soft, answers, side)
    B, L, _ = sp.inputs_embeds.shape
    for b, prompt in enumerate(prompts):
        real = sp.attention_mask[b].nonzero()[:, 0]
        n = len(real)
        assert (real == (torch.arange(n) + (L - n if side == "left" else 0))).all()
        # soft tokens exactly where the placeholders were
        for name in soft:
            pos = sp.soft_positions[name][b]
            assert torch.equal(sp.inputs_embeds[b, pos], soft[name][b])
        # rebuild the expected row: bos + text ids with the soft blocks spliced in + answer
        parts, ids_before = split_prompt(prompt), [1]
        expected = []
        for part in parts:
            if part in ("<ImageHere>", "<HistoryHere>"):
                expected.append(embed(torch.tensor(ids_before)) if ids_before else torch.zeros(0, 8))
                expected.append(soft["image" if part == "<ImageHere>" else "history"][b])
                ids_before = []
            else:
                ids_before += tok(part)["input_ids"]
        expected.append(embed(torch.tensor(ids_before + answers[b])))
        expected = torch.cat(expected)
        assert torch.allclose(sp.inputs_embeds[b, real], expected)
        # labels: -100 on every prompt position and on padding, the answer ids at the end
        labels = sp.labels[b, real]
        k = len(answers[b])
        assert (labels[:-k] == -100).all() and labels[-k:].tolist() == answers[b]
        assert (sp.labels[b][sp.attention_mask[b] == 0] == -100).all()
        assert sp.position_ids[b, real].tolist() == list(range(n))
        assert int(sp.prompt_lengths[b]) == n - k


def test_missing_soft_tokens_is_an_error():
    with pytest.raises(ValueError, match="history"):
        splice(CharTokenizer(), torch.nn.Embedding(100, 8), ["<Img><ImageHere></Img><HistoryHere>"],
               {"image": torch.zeros(1, 2, 8)})


def test_right_padding_needs_no_mask_for_the_llm():
    """Under a causal LM, right padding changes no real position: the loss and every gradient
    are bitwise those with the padding mask, so `llm_mask` gives None (attention then skips the
    blocks above the diagonal). Rows of ~120 to ~700 positions cross the CPU kernel's blocks."""
    from transformers import LlamaConfig, LlamaForCausalLM

    torch.manual_seed(0)
    llm = LlamaForCausalLM(LlamaConfig(vocab_size=100, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                       num_attention_heads=4, max_position_embeddings=1024))
    tok = CharTokenizer()
    prompts = [f"{'ab' * n} <Img><ImageHere></Img> cd" for n in (40, 330, 170)]
    soft = {"image": torch.randn(3, 32, 32)}
    answers = [[5, 6, 7, 8], [8, 9], [10, 11, 12]]

    def loss_and_grads(side, mask_of):
        llm.zero_grad(set_to_none=True)
        sp = splice(tok, llm.get_input_embeddings(), prompts, soft, answers, side)
        loss = llm(inputs_embeds=sp.inputs_embeds, attention_mask=mask_of(sp), position_ids=sp.position_ids,
                   labels=sp.labels).loss
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in llm.parameters()]

    right = splice(tok, llm.get_input_embeddings(), prompts, soft, answers, "right")
    assert right.llm_mask is None and not right.attention_mask.all()
    masked = loss_and_grads("right", lambda sp: sp.attention_mask)
    implicit = loss_and_grads("right", lambda sp: sp.llm_mask)
    assert torch.equal(masked[0], implicit[0])
    assert all(torch.equal(a, b) for a, b in zip(masked[1], implicit[1]))
    left = splice(tok, llm.get_input_embeddings(), prompts, soft, answers, "left")
    assert left.llm_mask is left.attention_mask
    # the comparison can fail: left padding read without its mask changes the loss
    unmasked = loss_and_grads("left", lambda sp: None)[0]
    assert not torch.equal(unmasked, loss_and_grads("left", lambda sp: sp.llm_mask)[0])
