"""The align stage's parts (navllm/training/align.py): captions from what the simulator knows,
and the projection learning them with the LLM frozen."""
import numpy as np
import torch

from navllm.config import base_values
from navllm.models.llm import build_tiny_llm, load_llm
from navllm.sim.categories import BED, CHAIR, OTHER
from navllm.sim.home import generate_home
from navllm.training.align import ALIGNED_PROJECTION, align_projection, caption, frame_captions, visible_names

TINY = {"seed": 0, "vocab_size": 300, "hidden_size": 32, "intermediate_size": 64, "num_layers": 1,
        "num_heads": 2, "corpus_size": 60, "pretrain": {"steps": 40, "batch_size": 8, "lr": 3e-3}}


def test_captions_name_the_room_and_what_covers_the_frame():
    sem = np.full((10, 10, 1), -1, np.int8)
    sem[:4] = BED            # 40 %
    sem[4, :3] = CHAIR       # 3 %
    sem[5, 0] = OTHER        # 1 %: below min_share
    assert visible_names(sem, 0.02) == ["a bed", "a chair"]
    assert caption("bedroom", ["a bed", "a chair"]) == "There is a bed in the bedroom. There is a chair in the bedroom."
    assert caption(None, []) == "There is nothing in view in a doorway."
    home = generate_home(0, {"rooms": [2, 2], "room_size": [3.0, 3.5], "wall_height": 2.5, "wall_thickness": 0.1,
                             "door_width": 1.0, "distractors_per_room": [0, 1]})
    room = home.rooms[0]
    centre = np.array([[0.5 * (room.bounds[0] + room.bounds[2]), 0.5 * (room.bounds[1] + room.bounds[3])]])
    assert frame_captions(home, centre, sem[None], 0.02)[0].endswith(f"in the {room.kind.replace('_', ' ')}.")


def caption_loss(llm, tok, proj, features, captions) -> float:
    """The LLM's loss on the captions of every frame at once (what align lowers)."""
    from navllm.models.prompt import encode_text, splice
    from navllm.training.align import ALIGN_PROMPT

    embed = llm.get_input_embeddings()
    answers = [encode_text(tok, c) + [tok.eos_token_id] for c in captions]
    with torch.no_grad():
        sp = splice(tok, embed, [ALIGN_PROMPT] * len(captions), {"image": proj(features)}, answers)
        return llm(inputs_embeds=sp.inputs_embeds, attention_mask=sp.attention_mask,
                   position_ids=sp.position_ids, labels=sp.labels).loss.item()


def test_align_trains_the_projection_only_and_lowers_the_caption_loss(tmp_path):
    from torch import nn

    from navllm.checkpoints import load_weights

    llm, tok = load_llm({**TINY, "path": str(build_tiny_llm(tmp_path / "llm", TINY, log=None)), "trainable": "all"})
    before = {k: v.clone() for k, v in llm.state_dict().items()}
    g = torch.Generator().manual_seed(0)
    features = torch.randn(6, 32, 8, generator=g)
    captions = [caption("bedroom", ["a bed"]), caption("kitchen", ["a chair", "other furniture"])] * 3
    cfg = base_values("training.align", episodes=1, frame_stride=1, min_share=0.02, steps=60, batch_size=6, lr=5e-2,
                      warmup=1, checkpoint_every=20, log_every=1, seed=0)
    torch.manual_seed(0)                      # the projection align starts from (seeded by cfg.seed)
    start = nn.Linear(8, llm.config.hidden_size)
    logged = []
    out, metrics = align_projection(llm, tok, features, captions, cfg, tmp_path,
                                    log_metric=lambda name, v, step: logged.append(name), progress=False)
    assert out == tmp_path / ALIGNED_PROJECTION and out.is_file() and "align/caption_loss" in logged
    aligned = nn.Linear(8, llm.config.hidden_size)
    aligned.load_state_dict({k.removeprefix("obs_proj."): v for k, v in load_weights(out).items()})
    first, last = (caption_loss(llm, tok, p, features, captions) for p in (start, aligned))
    assert last < first - 0.005, (first, last)  # a toy LLM (32 wide, 40 LM steps): soft tokens move it a little
    assert all(torch.equal(before[k], v) for k, v in llm.state_dict().items())  # the LLM stayed frozen
    assert not list(tmp_path.glob("checkpoint_*"))                              # removed once done
