"""An evaluation cut into rounds of test homes (navllm.ablate's rounds) gives the records, the
metrics and the report of one unsplit evaluation, and an interim round's report says it is one."""
import re
import shutil

import pytest
from mlflow.tracking import MlflowClient

from navllm.config import load_config
from navllm.report import build_report
from navllm.run import run

pytestmark = pytest.mark.slow
# SemExp's frontier rule: the cheapest row on real stages (no trained policy); tiny's test split
# has 2 homes of 4 episodes, so the first round is the first home.
FAST = ["+variant=semexp", "semexp.goal_policy=frontier", "sim.max_steps=40", "sim.splits.train.scenes=2",
        "sim.splits.train.episodes=4", "training.segmenter.episodes=2", "training.segmenter.steps=4",
        "training.segmenter.val_views=1", "report.bootstrap_resamples=200", "report.log_to_mlflow=false",
        # the report's defaults, given: it composes no config of its own
        "report.default_mix_weight=0.8", "report.identity.max_steps=40", "report.identity.val_episodes=8",
        "report.identity.val_max_steps=40"]


def _eval_entry(cache, episodes: int):
    client_dirs = [d for d in (cache / "eval").iterdir() if d.is_dir() and (d / "stage.json").exists()]
    found = [d for d in client_dirs if f'"episodes": {episodes},' in (d / "stage.json").read_text()]
    assert len(found) == 1, found
    return found[0]


def _numbers(report_md: str) -> str:
    """The report from its tables on, without what names a particular run or time."""
    body = report_md[report_md.index("## Tables"):report_md.index("## Appendix")]
    return re.sub(r"`[0-9a-f]{8,32}`", "`<id>`", body)


def test_an_eval_in_rounds_gives_the_unsplit_records_and_report(tmp_path):
    split, whole = tmp_path / "split", tmp_path / "whole"
    cache = tmp_path / "cache"  # shared: the stages above the eval are computed once
    over = lambda store, *more: ["profile=tiny", f"cache_dir={cache}", f"tracking.uri=sqlite:///{store}/mlflow.db",  # noqa: E731
                                 f"report.dir={store}/report", *FAST, *more]
    first = run(load_config(over(split, "eval.episodes=4")))  # round 1: the first home
    interim_md = build_report(load_config(over(split, "report.identity.episodes=4"))).markdown.read_text()
    last = run(load_config(over(split)))  # round 2: the second home, the first one's records reused
    final = build_report(load_config(over(split, "report.identity.episodes=8")))
    assert first["episodes"] == 4 and last["episodes"] == 8
    log = MlflowClient(f"sqlite:///{split}/mlflow.db")
    prefix_tags = [r.data.tags.get("navllm.eval.prefix_key") for r in log.search_runs(
        [log.get_experiment_by_name("navllm-tiny").experiment_id], "tags.`navllm.stage` = 'eval'")]
    assert sorted(prefix_tags, key=str) == [None, _eval_entry(cache, 4).name]

    in_rounds = _eval_entry(cache, 8)
    shutil.move(cache / "eval", tmp_path / "eval_in_rounds")  # the unsplit eval finds no earlier round
    unsplit = run(load_config(over(whole)))
    unsplit_report = build_report(load_config(over(whole, "report.identity.episodes=8")))
    for name in ("episodes.csv", "trajectories.json"):
        assert (tmp_path / "eval_in_rounds" / in_rounds.name / name).read_bytes() == \
            (_eval_entry(cache, 8) / name).read_bytes()
    assert {k: v for k, v in last.items() if k != "wall_time_s"} == \
        {k: v for k, v in unsplit.items() if k != "wall_time_s"}
    assert _numbers(final.markdown.read_text()) == _numbers(unsplit_report.markdown.read_text())
    assert final.markdown.read_text().splitlines()[0] == unsplit_report.markdown.read_text().splitlines()[0]
    assert "interim" not in final.markdown.read_text().splitlines()[0]

    assert interim_md.splitlines()[0] == "interim: 4 of 8 test episodes, 1 of 2 homes"
    assert "interim" in interim_md[interim_md.index("## Findings"):interim_md.index("## How runs")]
