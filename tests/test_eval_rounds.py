"""An evaluation cut into rounds of test homes (navllm.ablate's rounds) gives the records, the
metrics and the report of one unsplit evaluation, and an interim round's report says it is one."""
import re
import shutil
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from navllm import ablate
from navllm.config import load_config
from navllm.report import build_report
from navllm.run import run

pytestmark = pytest.mark.slow
# SemExp's frontier rule: the cheapest row on real stages (no trained policy); tiny's test split
# has 2 homes of 4 episodes, so the first round is the first home.
FAST = ["semexp.goal_policy=frontier", "sim.max_steps=40", "sim.splits.train.scenes=2",
        "sim.splits.train.episodes=4", "training.segmenter.episodes=2", "training.segmenter.steps=4",
        "training.segmenter.val_views=1", "report.bootstrap_resamples=200", "report.log_to_mlflow=false",
        # the report's defaults at these settings, given: it composes no config of its own
        "report.default_mix_weight=0.8", "report.identity.episodes=8", "report.identity.max_steps=40",
        "report.identity.val_episodes=8", "report.identity.val_max_steps=40"]


def _eval_entry(cache, episodes: int, stage_dir: str = "eval"):
    entries = [d for d in (cache / stage_dir).iterdir() if d.is_dir() and (d / "stage.json").exists()]
    found = [d for d in entries if f'"episodes": {episodes},' in (d / "stage.json").read_text()]
    assert len(found) == 1, found
    return found[0]


def _numbers(report_md: str) -> str:
    """The report from its tables on, without what names a particular run or time."""
    body = report_md[report_md.index("## Tables"):report_md.index("## Appendix")]
    return re.sub(r"`[0-9a-f]{8,32}`", "`<id>`", body)


def test_an_ablation_in_rounds_gives_the_unsplit_records_and_report(tmp_path, monkeypatch, capsys):
    """Two rounds of the ablation (SemExp on tiny's first home, then on both) and one unsplit eval:
    the same records byte for byte, the same metrics and the same report tables; the first
    round's interim report says so in its first line and in its verdicts."""
    monkeypatch.chdir(tmp_path)  # the jobs' Hydra output dirs land here
    cache = tmp_path / "cache"  # shared: the stages above the eval are computed once
    over = lambda store: ["profile=tiny", f"cache_dir={cache}", f"tracking.uri=sqlite:///{store}/mlflow.db",  # noqa: E731
                          f"report.dir={store}/report", *FAST]
    split, whole = tmp_path / "split", tmp_path / "whole"
    assert ablate.main([*over(split), f"ablate.log_dir={split}/logs", "ablate.jobs_order=[semexp]",
                        "ablate.round_homes=[1]", "report.log_to_mlflow=true"]) == 0
    out = capsys.readouterr().out
    assert "semexp round 1: done" in out and "semexp round 2: done" in out
    assert "round 1 of 2 done" in out and "(interim: 4 of 8 test episodes, 1 of 2 homes)" in out
    client = MlflowClient(f"sqlite:///{split}/mlflow.db")
    experiment = client.get_experiment_by_name("navllm-tiny").experiment_id
    evals = client.search_runs([experiment], "tags.`navllm.stage` = 'eval'", order_by=["attributes.start_time ASC"])
    assert [r.data.tags.get("navllm.eval.prefix_key") for r in evals] == [None, _eval_entry(cache, 4).name]
    reports = client.search_runs([experiment], "tags.`navllm.stage` = 'report'", order_by=["attributes.start_time ASC"])
    interim_md = Path(client.download_artifacts(reports[0].info.run_id, "report.md", str(tmp_path))).read_text()
    assert interim_md.splitlines()[0] == "interim: 4 of 8 test episodes, 1 of 2 homes"
    findings = interim_md[interim_md.index("## Findings"):interim_md.index("## How runs")]
    assert "**Interim verdicts**" in findings and "(interim) |" in findings
    final_md = (split / "report" / "report.md").read_text()
    assert not final_md.startswith("interim") and "(interim)" not in final_md
    assert "1 test run(s) on the first episodes only (an ablation's earlier rounds" in final_md

    in_rounds = tmp_path / "eval_in_rounds"
    shutil.move(cache / "eval", in_rounds)  # the unsplit eval finds no earlier round
    unsplit = run(load_config(["+variant=semexp", *over(whole)]))
    unsplit_md = build_report(load_config(over(whole)), overrides=over(whole)).markdown.read_text()
    for name in ("episodes.csv", "trajectories.json"):
        assert (_eval_entry(tmp_path, 8, "eval_in_rounds") / name).read_bytes() == \
            (_eval_entry(cache, 8) / name).read_bytes()
    assert evals[-1].data.metrics["success"] == unsplit["success"] and unsplit["episodes"] == 8
    assert _numbers(final_md) == _numbers(unsplit_md)


def test_finished_episodes_keep_whole_lines_and_drop_the_one_a_kill_cut(tmp_path):
    """An eval killed while it appended a record leaves a line without its newline: the next
    attempt drops that line (its episode is played again) and appends after the whole ones."""
    from navllm.stages import FinishedEpisodes

    first = FinishedEpisodes(tmp_path)
    first.add({"episode_id": "a", "success": 1.0, "path": [[0.1, 0.2]], "followed_suggestion": None})
    first.add({"episode_id": "b", "success": 0.0, "path": [[1 / 3, 2.0]], "followed_suggestion": 7})
    with open(first.path, "a") as f:
        f.write('{"episode_id": "c", "succ')  # the kill landed here
    again = FinishedEpisodes(tmp_path)
    assert list(again.records) == ["a", "b"]
    assert again.records["b"] == {"episode_id": "b", "success": 0.0, "path": [[1 / 3, 2.0]],
                                  "followed_suggestion": 7}  # floats back exactly
    again.add({"episode_id": "c", "success": 1.0, "path": [], "followed_suggestion": None})
    assert list(FinishedEpisodes(tmp_path).records) == ["a", "b", "c"]
    again.remove()
    assert not again.path.exists()
