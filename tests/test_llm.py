"""The tiny LLM backbone: built locally, saved and reloaded through from_pretrained; trainable modes."""
import numpy as np
import pytest
import torch
from transformers import AutoModelForCausalLM
from transformers.utils import logging

from navllm.models.llm import (LoRALinear, build_tiny_llm, compute_kept_positions_only, load_llm, resolve_llm_path,
                               set_trainable)

logging.disable_progress_bar()
logging.set_verbosity_error()
TINY = {"name": "tiny", "seed": 0, "vocab_size": 400, "hidden_size": 32, "intermediate_size": 64, "num_layers": 1,
        "num_heads": 2, "corpus_size": 100, "pretrain": {"steps": 3, "batch_size": 4, "lr": 1e-3}}


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    torch.set_num_threads(1)
    return build_tiny_llm(tmp_path_factory.mktemp("llm") / "tiny", TINY, log=None)


def test_save_reload_gives_identical_logits(tiny_dir):
    model, tok = load_llm({**TINY, "path": str(tiny_dir)})
    again = AutoModelForCausalLM.from_pretrained(tiny_dir).eval()
    ids = torch.tensor([tok("Stop with probability 0.03, move forward", add_special_tokens=False)["input_ids"]])
    with torch.no_grad():
        assert torch.equal(model(input_ids=ids).logits, again(input_ids=ids).logits)
    # digits are single tokens, decoding is exact, the special tokens exist
    assert [len(tok(d, add_special_tokens=False)["input_ids"]) for d in "0123456789"] == [1] * 10
    text = "Stop with probability 0.03, move forward with probability 0.97"
    assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text
    assert None not in (tok.bos_token_id, tok.eos_token_id, tok.pad_token_id)


def test_tiny_build_is_deterministic(tiny_dir, tmp_path):
    other = build_tiny_llm(tmp_path / "again", TINY, log=None)
    a = AutoModelForCausalLM.from_pretrained(tiny_dir).state_dict()
    b = AutoModelForCausalLM.from_pretrained(other).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_cache_dir_build(tmp_path):
    path = resolve_llm_path({**TINY, "pretrain": {"steps": 0}}, tmp_path, log=None)
    assert (path / "config.json").is_file() and path.parent.name == "llm_tiny"


def test_missing_path_names_llm_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="llm.path"):
        load_llm({"name": "hf", "path": str(tmp_path / "nope")})
    with pytest.raises(ValueError, match="llm.path"):
        load_llm({"name": "hf", "path": None})
    with pytest.raises(ValueError, match="llm.trainable"):
        set_trainable(torch.nn.Linear(2, 2), "some")


def test_trainable_modes(tiny_dir):
    frozen, _ = load_llm({**TINY, "path": str(tiny_dir), "trainable": "projections"})
    assert not any(p.requires_grad for p in frozen.parameters())
    full, _ = load_llm({**TINY, "path": str(tiny_dir), "trainable": "all"})
    assert all(p.requires_grad for p in full.parameters())
    lora, tok = load_llm({**TINY, "path": str(tiny_dir), "trainable": "lora",
                          "lora": {"r": 4, "alpha": 8, "targets": ["q_proj", "v_proj"]}})
    wrapped = [m for m in lora.modules() if isinstance(m, LoRALinear)]
    assert len(wrapped) == 2 * TINY["num_layers"]
    trainable = {n for n, p in lora.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    ids = torch.tensor([[5, 6, 7, 8]])
    with torch.no_grad():  # B starts at zero: LoRA leaves the model unchanged
        assert torch.allclose(lora(input_ids=ids).logits, frozen(input_ids=ids).logits, atol=1e-6)
    loss = lora(input_ids=ids, labels=ids).loss
    loss.backward()
    assert all(p.grad is not None for n, p in lora.named_parameters() if "lora_B" in n)


def test_pickled_weights_are_refused(tiny_dir, tmp_path):
    """A checkpoint of .bin (pickle) weights is never loaded: the loader and the up-front check
    both say safetensors only."""
    import shutil

    from omegaconf import OmegaConf

    from navllm.validate import ConfigError, check_checkpoint_path

    pickled = tmp_path / "pickled"  # the same checkpoint with its weights as a pickle
    shutil.copytree(tiny_dir, pickled)
    (pickled / "model.safetensors").unlink()
    torch.save(AutoModelForCausalLM.from_pretrained(tiny_dir).state_dict(), pickled / "pytorch_model.bin")
    assert not list(pickled.glob("*.safetensors")) and list(pickled.glob("*.bin"))
    with pytest.raises(ValueError, match="safetensors only"):
        load_llm({**TINY, "path": str(pickled)})
    cfg = OmegaConf.create({"llm": {"name": "hf", "path": str(pickled)}})
    with pytest.raises(ConfigError, match=r"llm.path=.*no \*.safetensors weights.*pytorch_model.bin"):
        check_checkpoint_path(cfg, "llm", "a checkpoint")


def test_pretraining_corpus_is_about_the_train_homes_and_holds_no_answer(tiny_dir):
    """The LM corpus is general text about homes (LLaMA's commonsense in the small): no line the
    answer parser reads as an answer, no answer-template text, nothing about the val homes."""
    from navllm.models.answers import SEGMENTS, _TEMPLATE, format_action, format_distribution, parse_action, \
        parse_distribution
    from navllm.models.llm import CORPUS_FILE, default_corpus_homes, home_corpus
    from navllm.sim.config import load_sim_config
    from navllm.sim.episodes import split_seeds
    from navllm.sim.home import generate_home

    lines = (tiny_dir / CORPUS_FILE).read_text().splitlines()
    assert len(lines) == TINY["corpus_size"]
    probs = np.array([0.1, 0.4, 0.2, 0.2, 0.05, 0.05])
    for answer in (format_distribution(probs), format_action(3)):  # the checks below do catch answers
        assert parse_distribution(answer) is not None or parse_action(answer) is not None
    for line in lines + home_corpus(default_corpus_homes(), 400, seed=1):
        assert parse_distribution(line) is None and parse_action(line) is None, line
        assert _TEMPLATE.search(line) is None and "probability" not in line, line
        assert not any(seg.strip() in line for seg in SEGMENTS), line
    # one home's corpus names only its own rooms (the llm stage passes the train split's homes)
    sim = load_sim_config("tiny")
    home = generate_home(split_seeds("train", sim)[0], sim["home"])
    kinds = {r.kind.replace("_", " ") for r in home.rooms}
    others = {"living room", "bedroom", "bathroom", "kitchen", "dining room", "office"} - kinds
    text = " ".join(home_corpus([home], 50, seed=0))
    assert all(k in text for k in kinds) and not any(f"the {k}" in text for k in others)


def test_kept_positions_only_gives_the_same_logits_and_cache(tiny_dir):
    """compute_kept_positions_only: the last layer on the kept positions alone, bitwise the same."""
    from transformers import DynamicCache
    full, _ = load_llm({**TINY, "path": str(tiny_dir)})
    kept, _ = load_llm({**TINY, "path": str(tiny_dir)})
    compute_kept_positions_only(kept)
    g = torch.Generator().manual_seed(0)
    B, P, L = 4, 5, 40
    prefix = torch.randint(4, 300, (B, P), generator=g)
    ids = torch.randint(4, 300, (B, L), generator=g)
    mask = torch.ones(B, P + L, dtype=torch.long)
    mask[1, P:P + 7] = 0  # padding columns inside a row, as fixed_batches lays them out
    pos = (mask.cumsum(-1) - 1).clamp(min=0) * mask
    for keep in (torch.tensor([3, 17, 30, 38, 39]), 1, torch.tensor([39])):
        outs = []
        for model in (full, kept):
            cache = DynamicCache(config=model.config)
            with torch.no_grad():
                model(input_ids=prefix, attention_mask=mask[:, :P], position_ids=pos[:, :P], cache=cache, use_cache=True)
                logits = model(input_ids=ids, attention_mask=mask, position_ids=pos[:, P:], cache=cache, use_cache=True,
                               logits_to_keep=keep).logits
            outs.append((logits, [(layer.keys, layer.values) for layer in cache.layers]))
        (a, cache_a), (b, cache_b) = outs
        assert torch.equal(a, b)
        assert all(torch.equal(ka, kb) and torch.equal(va, vb) for (ka, va), (kb, vb) in zip(cache_a, cache_b))
    with torch.enable_grad():  # training: the whole layer, gradients as before
        assert torch.equal(full(input_ids=ids).logits, kept(input_ids=ids).logits)
