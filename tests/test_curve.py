"""``hgar study --curve``: each trained variant's learning curve, a stage per point; an interrupted curve
resumes at its next point with the earlier points unchanged."""

import json

import pytest

from hgar_app import curve
from hgar_app.study import StudyArgs, run
from hgar_env.errors import UserError

SMOKE = dict(task="pusht", budget="smoke", steps=4, curve=(2, 4), curve_unit="steps")


def _measured(path):
    """A curve's rows without their seconds, which no two runs share."""
    return [{k: v for k, v in r.items() if k != "seconds"} for r in json.loads(path.read_text())]


def test_a_smoke_curve_writes_every_point_and_its_plot(tmp_path):
    out = tmp_path / "curve"
    run(StudyArgs("table1", out=str(out), **SMOKE))
    rows = json.loads((out / "curve.json").read_text())
    trained = [(r["variant"], r["point"], r["steps"]) for r in rows if r["point"] is not None]
    assert trained == [("H-GAR", "step2", 2), ("H-GAR", "step4", 4),
                       ("UVA-like (no GOS, no IAAR)", "step2", 2), ("UVA-like (no GOS, no IAAR)", "step4", 4)]
    assert all(r["success"] is not None and r["seconds"] > 0 for r in rows if r["point"] is not None)
    assert {r["variant"] for r in rows if r["point"] is None} == {"scripted expert", "random"}  # levels
    first = out / "h-gar" / "curve" / "step2"
    assert json.loads((first / "point.json").read_text())["steps"] == 2
    # the point's own copy of the weights, without the trainer's state; the last point is the run's checkpoint
    assert (first / "checkpoint" / "config.json").exists() and not (first / "checkpoint" / "train_state.pt").exists()
    assert (first / "eval" / "results.json").exists() and (out / "h-gar" / "eval" / "results.json").exists()
    assert (first / "checkpoint" / "model.safetensors").read_bytes() != \
        (out / "h-gar" / "pretrain" / "checkpoint" / "model.safetensors").read_bytes()
    md = (out / "curve.md").read_text()
    assert "| H-GAR | step2 |" in md and "| random | reference |" in md
    assert "--curve 2 4 --curve-unit steps" in md  # the command that reproduces it
    assert (out / "curve.png").stat().st_size > 0
    assert "| H-GAR | `full` |" in (out / "table.md").read_text()  # the last point is the table's row


def test_a_curve_interrupted_between_two_points_resumes_at_the_next_one(tmp_path, monkeypatch, capsys):
    run(StudyArgs("table1", out=str(tmp_path / "straight"), **SMOKE))
    real = curve.train_to

    def stopped_before_the_second_point(pre, point, *a):
        if point.label == "step4":
            raise KeyboardInterrupt
        real(pre, point, *a)

    monkeypatch.setattr(curve, "train_to", stopped_before_the_second_point)
    out = tmp_path / "killed"
    with pytest.raises(KeyboardInterrupt, match=r"\(pretrain h-gar to step4\)"):
        run(StudyArgs("table1", out=str(out), **SMOKE))
    point = out / "h-gar" / "curve" / "step2"
    kept = {p: (point / p).read_bytes() for p in ("point.json", "eval/results.json", "checkpoint/model.safetensors")}
    monkeypatch.setattr(curve, "train_to", real)
    capsys.readouterr()
    run(StudyArgs("table1", out=str(out), **SMOKE))
    said = capsys.readouterr().out
    assert "evaluate H-GAR at 2 steps (2 seeds): done before, reused" in said
    assert "pretrain H-GAR (full) to 4 steps: running" in said
    assert {p: (point / p).read_bytes() for p in kept} == kept  # the earlier point unchanged
    assert _measured(out / "curve.json") == _measured(tmp_path / "straight" / "curve.json")


def test_a_curve_until_flat_ends_at_two_agreeing_points_and_a_run_without_it_trains_on(tmp_path, capsys):
    from hgar_app.study import rows

    out, three = tmp_path / "flat", dict(SMOKE, curve=(2, 3, 4))
    run(StudyArgs("table1", out=str(out), curve_until_flat=True, **three))
    first, second = (json.loads((out / "h-gar" / "curve" / p / "eval" / "results.json").read_text())["metrics"]
                     for p in ("step2", "step3"))
    assert curve.agree(first, second)  # the smoke policies, 2 seeds each: wide intervals that overlap
    points = [(r["variant"], r["point"], r["flat_after"]) for r in json.loads((out / "curve.json").read_text())
              if r["point"] is not None]
    assert points == [(v, p, ["step2", "step3"] if p == "step4" else None)
                      for v in ("H-GAR", "UVA-like (no GOS, no IAAR)") for p in ("step2", "step3", "step4")]
    assert curve._saved_step(out / "h-gar" / "pretrain" / "checkpoint") == 3  # step 4 never trained
    assert not (out / "h-gar" / "eval").exists()
    md = (out / "curve.md").read_text()
    assert "| H-GAR | step4 | - | - | not trained: step2 and step3 agree | - |" in md and "--curve-until-flat" in md
    full = next(r for r in rows(StudyArgs("table1", out=str(out), curve_until_flat=True, **three), out)
                if r["ablation"] == "full")
    assert (full["episodes"], full["success"]) == (first["episodes"], second["success_rate"])  # its last point's row
    capsys.readouterr()
    run(StudyArgs("table1", out=str(out), **three))  # the same study without the option: the skipped points train
    said = capsys.readouterr().out
    assert "evaluate H-GAR at 3 steps (2 seeds): done before, reused" in said
    assert "pretrain H-GAR (full) to 4 steps: running" in said
    assert curve._saved_step(out / "h-gar" / "pretrain" / "checkpoint") == 4
    assert (out / "h-gar" / "eval" / "results.json").exists()
    with pytest.raises(UserError, match="--curve-until-flat ends a learning curve early: give --curve too"):
        StudyArgs("table1", task="pusht", curve_until_flat=True)


def test_a_curve_in_minutes_stops_each_variant_at_its_own_clock(tmp_path):
    out = tmp_path / "minutes"
    run(StudyArgs("table1", out=str(out), task="pusht", budget="smoke", steps=100000, curve=(0.05, 0.1)))
    rows = [r for r in json.loads((out / "curve.json").read_text()) if r["point"] is not None]
    assert [r["point"] for r in rows] == ["0.05min", "0.1min"] * 2
    for first, second in (rows[:2], rows[2:]):
        assert 3 <= first["seconds"] < second["seconds"] and 0 < first["steps"] < second["steps"] < 100000


@pytest.mark.parametrize("kw, said", [
    (dict(curve=(15, 30)), "--curve needs --steps"),
    (dict(curve=(30, 15), steps=100), "increasing positive points, got 30 15"),
    (dict(curve=(0, 15), steps=100), "increasing positive points"),
    (dict(curve=(50, 200), steps=100, curve_unit="steps"), "whole steps up to --steps 100"),
    (dict(curve=(50, 60.5), steps=100, curve_unit="steps"), "whole steps"),
    (dict(curve=(5, 20), steps=100, lerobot_steps=10, curve_unit="steps"), "up to --lerobot-steps 10 too"),
    (dict(lerobot_steps=10, lerobot_workers=-1), "--lerobot-workers must be 0 or more, got -1"),
])
def test_a_bad_curve_is_refused_in_one_line(kw, said):
    with pytest.raises(UserError, match=said):
        StudyArgs("table1", task="pusht", **kw)


def test_pretraining_stops_at_a_step_inside_its_schedule():
    from hgar_policy.train import TrainArgs

    with pytest.raises(UserError, match=r"--stop-at must be in \[1, --steps 10\], got 11"):
        TrainArgs(task="pusht", data="x.zarr", steps=10, stop_at=11)
