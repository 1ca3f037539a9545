"""``hgar study``: a killed study resumes at its next unfinished variant with the finished ones' results
unchanged; each ablation name changes only what it names."""

import json
import re

import pytest

from hgar_app import study
from hgar_app.study import StudyArgs, run
from hgar_policy.config import ABLATIONS, PRESETS, HGARConfig, preset


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_each_ablation_changes_only_what_it_names(name):
    base, changed = preset("tiny"), preset("tiny", name)
    differ = {f for f in HGARConfig.__dataclass_fields__ if getattr(base, f) != getattr(changed, f)}
    assert differ == {k for k, v in ABLATIONS[name].items() if getattr(base, k) != v}
    assert differ or name == "full"
    for size in PRESETS:  # on every preset
        assert preset(size, name).replace(**{k: getattr(preset(size), k) for k in ABLATIONS[name]}) == preset(size)


def test_a_killed_study_resumes_at_the_next_variant_and_keeps_the_finished_ones(tmp_path, monkeypatch, capsys):
    kw = dict(task="pusht", budget="smoke")
    straight = run(StudyArgs("table5", out=str(tmp_path / "straight"), **kw))
    evaluate_stage = study.evaluate_stage

    def killed_at_the_second_eval(policy, task, out, ev_kw):
        if "random-intermediate" in str(out):
            raise KeyboardInterrupt
        evaluate_stage(policy, task, out, ev_kw)

    monkeypatch.setattr(study, "evaluate_stage", killed_at_the_second_eval)
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt, match=r"stage 5/8 \(eval a-random-intermediate-frame\)"):
        run(StudyArgs("table5", out=str(out), **kw))
    first = (out / "goal-frame" / "eval" / "results.json").read_bytes()
    # the table the first evaluation wrote: its row, and the rows still to come
    partial = (out / "table.md").read_text()
    assert re.search(r"\| goal frame \| `full` \| \d+% \(", partial)
    assert "| a random intermediate frame | `goal-random-frame` | not evaluated yet | - | - |" in partial
    monkeypatch.setattr(study, "evaluate_stage", evaluate_stage)
    capsys.readouterr()
    run(StudyArgs("table5", out=str(out), **kw))
    said = capsys.readouterr().out
    assert "[3/8] evaluate goal frame (2 seeds): done before, reused" in said
    assert "[5/8] evaluate a random intermediate frame (2 seeds): running" in said
    assert (out / "goal-frame" / "eval" / "results.json").read_bytes() == first  # not run again
    # the resumed study's table is the uninterrupted one's
    assert json.loads((out / "table.json").read_text()) == json.loads((tmp_path / "straight" / "table.json").read_text())
    assert (out / "table.png").exists() and "| goal frame | `full` |" in straight.read_text()


def test_a_study_moved_without_its_data_and_checkpoints_reruns_only_what_its_unfinished_stages_read(tmp_path, capsys):
    """A study carried to another machine with its results but not its demonstrations or checkpoints (they
    are large): the finished variants' evaluations are kept as they are, a variant trained but not yet
    evaluated is trained again from re-collected demonstrations, and the table is the uninterrupted one's."""
    import shutil

    kw = dict(task="pusht", budget="smoke")
    straight = tmp_path / "straight"
    run(StudyArgs("table5", out=str(straight), **kw))
    moved = tmp_path / "moved"
    shutil.copytree(straight, moved, ignore=shutil.ignore_patterns("demos.zarr", "checkpoint"))
    first = (moved / "goal-frame" / "eval" / "results.json").read_bytes()
    capsys.readouterr()
    run(StudyArgs("table5", out=str(moved), **kw))  # everything evaluated: nothing runs again
    said = capsys.readouterr().out
    assert said.count("done before, reused") == 7 and not (moved / "demos.zarr").exists()
    # the second variant's evaluation lost too: it needs its checkpoint, which needs the demonstrations
    shutil.rmtree(moved / "a-random-intermediate-frame" / "eval")
    run(StudyArgs("table5", out=str(moved), **kw))
    said = capsys.readouterr().out
    assert "[1/8] collect 3 expert demonstrations: running, its result gone: again" in said
    assert re.search(r"\[2/8\] pretrain goal frame \(.*\): done before, reused", said)
    assert re.search(r"\[4/8\] pretrain a random intermediate frame \(.*\): running, its result gone: again", said)
    assert re.search(r"\[5/8\] evaluate a random intermediate frame \(.*\): running, its result gone: again", said)
    assert re.search(r"\[6/8\] pretrain uniform intermediate frames \(.*\): done before, reused", said)
    assert (moved / "goal-frame" / "eval" / "results.json").read_bytes() == first
    assert json.loads((moved / "table.json").read_text()) == json.loads((straight / "table.json").read_text())


def test_a_study_directory_with_other_settings_is_refused(tmp_path):
    run(StudyArgs("table5", task="pusht", budget="smoke", out=str(tmp_path / "s")))
    with pytest.raises(ValueError, match="holds a study with other settings .*steps 4 -> 5"):
        run(StudyArgs("table5", task="pusht", budget="smoke", steps=5, out=str(tmp_path / "s")))


def test_the_combined_study_trains_each_ablation_once_and_writes_each_table(tmp_path, monkeypatch):
    for name in ("table4", "table6"):  # the full model and one other row of each: enough here
        title, variants = study.STUDIES[name]
        monkeypatch.setitem(study.STUDIES, name, (title, variants[:2]))
    table = run(StudyArgs("ablations", task="pusht", budget="smoke", out=str(tmp_path / "s"))).read_text()
    trained = sorted(p.parent.name for p in (tmp_path / "s").glob("*/pretrain"))
    assert trained == sorted(["h-gar-gos-iaar-with-the-bank", "no-gos-no-iaar", "a-random-intermediate-frame",
                              "uniform-intermediate-frames", "fifo-32"])
    for name in study.COMBINED["ablations"]:
        assert f"## {study.STUDIES[name][0]}" in table
    # the full model's row is the same evaluation in each of the three tables
    full = [line.split("|")[3:5] for line in table.splitlines() if "| `full` |" in line]
    assert len(full) == 3 and full[0] == full[1] == full[2]


def test_the_paper_study_shares_table1_s_two_trained_rows_with_table4():
    args = StudyArgs("paper", task="pusht-m", lerobot_steps=10)
    variants = study.variants_of(args)
    keys = [study._key(v) for v in variants]
    assert len(keys) == len(set(keys)) == 14  # 11 ablations (2 of them Table 1's), DP, expert, random
    assert sum(v.ablation is not None for v in variants) == 11
    assert [v.name for v in variants[:5]] == ["scripted expert", "H-GAR", "UVA-like (no GOS, no IAAR)", "random",
                                              "Diffusion Policy (LeRobot)"]  # Table 1 first, under its names
    assert study.DIFFUSION_POLICY in study.table_variants(args, "table1")
    assert study.DIFFUSION_POLICY not in study.table_variants(args, "table4")
    with pytest.raises(ValueError, match="for table1 and paper only"):
        StudyArgs("ablations", lerobot_steps=10)


def test_pusht_m_low_dim_studies_train_in_the_goal_frame_unless_told_otherwise():
    assert study.stage_args(StudyArgs("table4", task="pusht-m"), study.STUDIES["table4"][1][0]).goal_frame is True
    args = StudyArgs("table4", task="pusht-m", goal_frame=False)
    assert study.stage_args(args, study.STUDIES["table4"][1][0]).goal_frame is False
    assert "--no-goal-frame" in study.command(args)
    assert StudyArgs("table4", task="pusht").goal_frame is False
    assert StudyArgs("table4", task="pusht-m", obs_mode="pixels").goal_frame is False
    with pytest.raises(ValueError, match="--goal-frame is for --obs-mode lowdim on pusht-m"):
        StudyArgs("table4", task="pusht", goal_frame=True)


def test_studies_train_the_paper_s_way_without_pretraining_s_default_bank_dropout():
    args = StudyArgs("ablations", task="pusht")
    assert {study.stage_args(args, v).bank_dropout for v in study.variants_of(args) if v.ablation} == {0.0}


def test_the_table_compares_each_row_with_h_gar_seed_by_seed(tmp_path):
    """The paired column is the mean of the per-seed score differences over the seeds both rows share, with
    a bootstrap interval of those differences; the paper's figures of Tables 4 to 6 stand beside the rows."""
    full = {100: 0.9, 101: 0.5, 102: 1.0, 103: 0.2}
    other = {100: 0.7, 101: 0.6, 102: 0.4, 103: 0.2, 104: 1.0}  # seed 104: not H-GAR's, left out
    for slug, scores in (("h-gar-gos-iaar-with-the-bank", full), ("gos-only", other)):
        eps = [{"seed": s, "score": v, "success": v > 0.95} for s, v in scores.items()]
        metrics = {"episodes": len(eps), "success_rate": sum(e["success"] for e in eps) / len(eps),
                   "success_ci95": [0.0, 1.0], "score": sum(scores.values()) / len(eps)}
        (tmp_path / slug / "eval").mkdir(parents=True)
        (tmp_path / slug / "eval" / "results.json").write_text(json.dumps({"metrics": metrics, "episodes": eps}))
    table = {r["ablation"]: r for r in study.rows(StudyArgs("table4", task="pusht-m"), tmp_path)}
    assert table["full"]["score_minus_full"] is None and table["no-gos-no-iaar"]["success"] is None
    diffs = [-0.2, 0.1, -0.6, 0.0]
    assert table["gos-only"]["score_minus_full"] == pytest.approx(sum(diffs) / 4)
    assert table["gos-only"]["score_minus_full_ci95"] == pytest.approx(study.bootstrap_ci(diffs))
    assert table["gos-only"]["paper"] == "PushT 0.92, PushT-M 0.82"
    lines = study._markdown(list(table.values()))
    assert "| GOS only | `gos-only` | 20% (0%-100%) | 0.580 (" in lines[4] and "| -0.175 (" in lines[4]
    assert "| no GOS, no IAAR | `no-gos-no-iaar` | not evaluated yet | - | - | PushT 0.90, PushT-M 0.78 |" in lines


def test_a_study_of_chosen_rows_trains_those_alone_with_its_training_seed(tmp_path):
    """``--variants full iaar-no-bank --seed 1``: Table 4's bank row again with another training seed; the
    other rows are neither trained nor tabled, and the seed is the pretraining's own and said."""
    args = StudyArgs("table4", task="pusht", budget="smoke", seed=1, variants=("full", "iaar-no-bank"),
                     out=str(tmp_path / "s"))
    assert [study._key(v) for v in study.variants_of(args)] == ["full", "iaar-no-bank"]
    assert {study.stage_args(args, v).seed for v in study.variants_of(args)} == {1}
    table = run(args).read_text()
    assert sorted(p.parent.name for p in (tmp_path / "s").glob("*/pretrain")) == \
        ["gos-iaar-without-the-bank", "h-gar-gos-iaar-with-the-bank"]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "`" in line]
    assert [re.search(r"`([^`]+)`", r)[1] for r in rows] == ["full", "iaar-no-bank"]
    assert "training seed 1" in table and "--seed 1 --variants full iaar-no-bank" in table
    saved = json.loads((tmp_path / "s" / "h-gar-gos-iaar-with-the-bank" / "pretrain" / "run.json").read_text())
    assert saved["args"]["seed"] == 1


@pytest.mark.parametrize("kw, said", [
    (dict(variants=("full", "bank-8")), r"--variants takes rows of table4: full, no-gos-no-iaar, gos-only, "
                                        r"iaar-no-bank; got full bank-8"),
    (dict(variants=()), "got none"),
])
def test_unknown_rows_are_refused_in_one_line(kw, said):
    with pytest.raises(ValueError, match=said):
        StudyArgs("table4", task="pusht", **kw)
