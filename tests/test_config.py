"""Every profile composes with every variant and baseline, every group has a schema that types
its YAML file (which alone holds the values), and bad input is refused clearly."""
import dataclasses

import pytest
from omegaconf import MISSING, OmegaConf

from navllm.config import CONF_DIR, PROFILES, available_variants, load_config, schemas, typed_configs
from navllm.validate import ConfigError

VARIANTS = available_variants()
EXPERIMENT_GROUPS = {"profile", "variant", "sweep", "hydra"}  # set keys anywhere; no navllm counterpart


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
    typed = typed_configs(cfg)  # every typed component builds (its range checks pass)
    assert {s.key for s in schemas()} == set(typed)


@pytest.mark.parametrize("schema", schemas(), ids=lambda s: s.file or s.key)
def test_schemas_state_types_and_the_yaml_the_values(schema):
    """Each default is written once, in the YAML file: its schema's fields (and theirs) are MISSING."""
    def missing_everywhere(cls) -> bool:
        return all(f.default is MISSING and (not dataclasses.is_dataclass(f.type) or missing_everywhere(f.type))
                   for f in dataclasses.fields(cls))

    assert missing_everywhere(schema.dataclass)


def test_base_config_is_the_yaml_files_values_with_changes():
    from navllm.config import base_config
    from navllm.training.ppo import PPOConfig

    ppo = base_config("training.ppo", rollout_steps=8, reward={"kind": "success"})
    assert isinstance(ppo, PPOConfig) and ppo.rollout_steps == 8 and ppo.updates == 2000  # conf/training/ppo.yaml
    assert ppo.reward.kind == "success" and ppo.reward.success_reward == 2.5
    with pytest.raises(ValueError, match="training.ppo.lr=0.0: must be > 0"):
        base_config("training.ppo", lr=0.0)


def test_config_groups_mirror_navllm_subpackages():
    package = CONF_DIR.parent / "navllm"
    for group in CONF_DIR.iterdir():
        if group.is_dir() and group.name not in EXPERIMENT_GROUPS and any(group.rglob("*.yaml")):
            assert (package / group.name).is_dir() or (package / f"{group.name}.py").is_file(), group


@pytest.mark.parametrize("override, message", [
    ("training.ppo.updatez=3", r"training.ppo.updatez: no such key in PPOConfig"),    # unknown key
    ("training.il.updates=many", r"training.il.updates='many': .* Integer"),          # wrong type
    ("semexp.map_size_m=[40]", r"semexp.map_size_m=\[40\]: .* Float"),
    ("policy.visual.backbone_size=3", r"policy.visual.backbone_size: no such key"),
    ("eval.episodes=abc", r"eval.episodes='abc': .* Integer \(EvalConfig\)\. Fix: set eval.episodes"),
    ("sim.max_steps=1.5", r"sim.max_steps=1.5: .* Integer \(SimConfig\)"),
    ("sim.splits.val.scenes=true", r"sim.splits.val.scenes=True: .* Integer"),
    ("report.confidence=high", r"report.confidence='high': .* Float"),
    ("ablate.jobs_order=il", r"ablate.jobs_order='il'"),
    ("tracking.uri=[a]", r"tracking.uri=\['a'\]"),   # (tracking takes extra keys: the sweeper's parent_run_id)
    ("llm.lora.r=1.5", r"llm.lora.r=1.5"),
    ("obs_encoder.vision.num_heads=four", r"obs_encoder.vision.num_heads='four'"),
    ("prompt.wraper=x", r"prompt.wraper: no such key"),
    ("model.collision_check=maybe", r"model.collision_check='maybe': .* Fix: .* type bool"),
])
def test_unknown_keys_and_wrong_types_fail_at_composition(override, message):
    """Every group has a schema: composing refuses a wrong key or type, in one line naming the key."""
    with pytest.raises(ConfigError, match=message) as refused:
        load_config(["+variant=il", "profile=tiny", override])
    assert len(str(refused.value).splitlines()) == 1 and "Fix: " in str(refused.value)


@pytest.mark.parametrize("override, message", [
    ("training.il.lr=0", r"training.il.lr=0.0: must be > 0"),
    ("training.ppo.num_minibatches=99", r"training.ppo.num_minibatches=99 exceeds"),
    ("training.rl_ft.actor_frozen_updates=-1", r"training.rl_ft.actor_frozen_updates=-1: must be >= 0"),
    ("training.rl_ft.reward.kind=dense", r"reward.kind='dense'"),
    ("training.finetune.batch_size=0", r"training.finetune.batch_size=0: must be a positive integer"),
    ("semexp.frontier=random", r"semexp.frontier='random'"),
    ("policy.extra_inputs=[sound]", r"policy.extra_inputs=\['sound'\]"),
    ("sim.splits.val.episodes=0", r"sim.splits.val.episodes=0: must be >= 1"),
    ("eval.num_envs=0", r"eval.num_envs=0: must be >= 1"),
    ("eval.mode=greedy", r"eval.mode='greedy': not one of default, sampled, argmax"),
    ("model.mix_weight=1.5", r"model.mix_weight=1.5: must be a weight in \[0, 1\]"),
    ("model.history=all", r"model.history='all': not one of collector"),
    ("llm.trainable=some", r"llm.trainable='some'"),
    ("report.confidence=1.5", r"report.confidence=1.5: must be in \(0, 1\)"),
])
def test_values_out_of_range_name_the_key_and_value(override, message):
    cfg = load_config(["+variant=il", "profile=tiny", override])  # composes: the types are right
    with pytest.raises(ValueError, match=message):
        typed_configs(cfg)


def test_the_old_group_spelling_names_the_new_one():
    from navllm.run import run

    with pytest.raises(ConfigError, match="models/llm=hf"):
        run(load_config(["+variant=il", "profile=tiny", "llm=hf"]))


def test_rl_ft_extends_ppo():
    """rl_ft.yaml states only what differs from ppo.yaml; the rest is ppo.yaml's."""
    cfg = load_config(["~profile"]).training
    differs = {k for k in cfg.ppo if cfg.ppo[k] != cfg.rl_ft[k]}
    assert differs == {"num_workers", "update_obs_norm", "reward", "linear_lr_decay"}
    assert set(cfg.rl_ft) - set(cfg.ppo) == {"critic_lr", "critic_warmup_updates", "actor_lr",
                                             "actor_frozen_updates", "actor_warmup_updates"}


def test_paper_profile_is_the_papers_scale():
    cfg = load_config(["+variant=full", "profile=paper"])
    assert cfg.sim.splits.train.scenes == 80 and cfg.sim.splits.test.scenes == 20
    assert cfg.sim.splits.test.episodes == 2000 and cfg.eval.split == "test" and cfg.eval.episodes == 2000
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
