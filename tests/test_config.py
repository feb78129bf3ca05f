"""Every profile composes with every variant and baseline, and bad input is refused clearly."""
import pytest
from omegaconf import OmegaConf

from navllm.config import PROFILES, available_variants, load_config

VARIANTS = available_variants()


def test_the_papers_variants_and_baselines_exist():
    expected = {"il", "rl", "rl_ft", "semexp", "full", "no_ft", "consecutive_obs",
                "direct_action", "no_collision_check"}
    assert expected <= set(VARIANTS)


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_profile_composes_with_every_variant(profile, variant):
    cfg = load_config([f"+variant={variant}", f"profile={profile}"])
    assert cfg.variant.name == variant and cfg.profile.name == profile
    OmegaConf.to_yaml(cfg, resolve=True)  # every interpolation resolves


def test_paper_profile_is_the_papers_scale():
    cfg = load_config(["+variant=full", "profile=paper"])
    assert cfg.sim.splits.train.scenes == 80 and cfg.sim.splits.val.scenes == 20
    assert cfg.sim.splits.val.episodes == 2000
    assert cfg.policy.visual.backbone == "resnet50" and cfg.policy.hidden_size == 2048
    assert cfg.training.finetune.iterations == 80000 and cfg.training.finetune.batch_size == 6
    assert cfg.llm.name == "hf" and cfg.obs_encoder.name == "blip2"


def test_variants_are_compositions_of_orthogonal_knobs():
    full = load_config(["+variant=full", "profile=tiny"]).model
    diffs = {}
    for v in ("no_ft", "consecutive_obs", "direct_action", "no_collision_check"):
        model = load_config([f"+variant={v}", "profile=tiny"]).model
        diffs[v] = {k for k in full if full[k] != model[k]}
    assert diffs["direct_action"] == {"output"}
    assert diffs["no_collision_check"] == {"collision_check"}
    assert diffs["consecutive_obs"] == {"history", "output"}
    assert diffs["no_ft"] == {"history", "output", "finetune"}


def test_mix_weight_outside_unit_interval_is_a_clear_error():
    from navllm.models.targets import check_mix_weight

    with pytest.raises(ValueError, match="model.mix_weight"):
        check_mix_weight(1.5)


def test_run_without_variant_names_the_fix():
    from navllm.run import run

    with pytest.raises(ConfigError, match=r"\+variant=NAME"):
        run(load_config(["profile=tiny"]))
