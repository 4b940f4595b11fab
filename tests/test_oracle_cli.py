"""``pplkit oracle train | eval | pack`` through the CLI: bad inputs, and a short Meta-World run."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.oracle.zoo import load_zoo
from pplkit.oracle.zoo_models import load_oracle

pytestmark = pytest.mark.slow  # oracle training through the CLI

runner = CliRunner()


def error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


def assert_user_error(result, fragment: str) -> None:
    assert result.exit_code == 2, result.output
    lines = error_lines(result)
    assert len(lines) == 1 and fragment in lines[0], result.output
    assert "Traceback" not in result.output


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--task", "button-press-v9", "--steps", "10"], "did you mean button-press-v3"),
        (["--task", "Pendulm-v1", "--steps", "10"], "did you mean Pendulum-v1"),  # --task: the same option as --env
        (["--env", "Pendulm-v1", "--steps", "10"], "did you mean Pendulum-v1"),
        (["--task", "button-press-v3", "--steps", "10", "--milestones", "0.5,0.2"], "not in increasing order"),
        (["--task", "button-press-v3", "--steps", "10", "--milestones", "0.2,1.5"], "outside (0, 1]"),
        (["--task", "button-press-v3", "--steps", "10", "--milestones", "0,0.5"], "outside (0, 1]"),
        (["--task", "button-press-v3", "--steps", "10", "--net", "256,x"], "layer sizes"),
        (["--task", "button-press-v3", "--steps", "0"], "steps must be positive"),
        (["--task", "button-press-v3"], "no step budget"),
        (["--steps", "10"], "no environment given"),
        (["--task", "button-press-v3", "--env", "Pendulum-v1", "--steps", "10"], "two environments given"),
    ],
)
def test_bad_train_options(tmp_path, args, fragment):
    result = runner.invoke(app, ["oracle", "train", *args, "--out", str(tmp_path / "run")])
    assert_user_error(result, fragment)
    assert not (tmp_path / "run").exists()  # nothing written


def test_bad_folders(tmp_path):
    result = runner.invoke(app, ["oracle", "train", "--resume", "--out", str(tmp_path)])
    assert_user_error(result, "is not a training run")
    (tmp_path / "notes.txt").write_text("mine")
    result = runner.invoke(app, ["oracle", "train", "--env", "Pendulum-v1", "--steps", "10", "--out", str(tmp_path)])
    assert_user_error(result, "non-empty folder that is not a training run")
    assert (tmp_path / "notes.txt").read_text() == "mine"
    result = runner.invoke(app, ["oracle", "eval", str(tmp_path / "nothing")])
    assert_user_error(result, "does not exist")
    result = runner.invoke(app, ["oracle", "eval", str(tmp_path)])
    assert_user_error(result, "is not a policy zoo")


def test_bad_config_file(tmp_path):
    cfg = tmp_path / "oracle.toml"
    cfg.write_text('task = "button-press-v3"\nsteps = 100\neval-evry = 5\n')
    result = runner.invoke(app, ["oracle", "train", "--config", str(cfg), "--out", str(tmp_path / "run")])
    assert_user_error(result, "did you mean 'eval-every'")


def test_help_has_examples():
    for command in ("train", "eval", "pack"):
        result = runner.invoke(app, ["oracle", command, "--help"], env={"COLUMNS": "200"})
        assert result.exit_code == 0 and "Example: pplkit oracle " + command in result.output


def test_pendulum_via_config_file_then_resume_is_refused_with_options(tmp_path):
    cfg = tmp_path / "oracle.toml"
    cfg.write_text('env = "Pendulum-v1"\nsteps = 400\nnet = [16, 16]\nlearning-starts = 100\neval-every = 200\n'
                   'eval-episodes = 2\nconfirm-episodes = 2\nmilestones = [-5000.0]\n')
    out = tmp_path / "run"
    # the command line wins over the file: 300 steps, not 400
    result = runner.invoke(app, ["oracle", "train", "--config", str(cfg), "--steps", "300", "--out", str(out)])
    assert result.exit_code == 0, result.output
    zoo = load_zoo(out)
    assert zoo.oracle.train_step == 300 and zoo.meta["config"]["net"] == [16, 16]
    assert [e.id for e in zoo.entries] == ["sac-step200-ret-5000", "sac-step300-oracle"]
    result = runner.invoke(app, ["oracle", "train", "--out", str(out), "--env", "Pendulum-v1", "--steps", "10"])
    assert_user_error(result, "already holds a training run")
    result = runner.invoke(app, ["oracle", "train", "--resume", "--out", str(out), "--seed", "3"])
    assert_user_error(result, "stored options")
    result = runner.invoke(app, ["oracle", "train", "--resume", "--out", str(out), "--steps", "100"])
    assert_user_error(result, "below the 300 steps")
    # --force starts over, removing what a run writes and nothing else
    (out / "notes.txt").write_text("mine")
    result = runner.invoke(app, ["oracle", "train", "--config", str(cfg), "--steps", "150", "--milestones=-9000,-8000",
                                 "--out", str(out), "--force"])
    assert result.exit_code == 0, result.output
    zoo = load_zoo(out)
    # no evaluation before step 200: the final model (screened at the end) is the only checkpoint
    assert [e.id for e in zoo.entries] == ["sac-step150-ret-9000", "sac-step150-ret-8000", "sac-step150-oracle"]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step00000150.zip"]
    assert (out / "notes.txt").read_text() == "mine"


@pytest.mark.slow
def test_metaworld_button_press_end_to_end(tmp_path):
    out = tmp_path / "bp"
    result = runner.invoke(app, [
        "oracle", "train", "--task", "button-press-v3", "--steps", "2000", "--net", "32,32", "--learning-starts", "500",
        "--eval-every", "1000", "--eval-episodes", "2", "--confirm-episodes", "2", "--heldout-episodes", "2",
        "--out", str(out)])
    assert result.exit_code == 0, result.output
    zoo = load_zoo(out)
    assert zoo.env.env_id == "button-press-v3" and zoo.env.source == "metaworld" and zoo.seed == 0
    assert zoo.meta["metric"] == "success_rate" and zoo.meta["milestones"] == [0.2, 0.5, 1.0]
    assert zoo.meta["versions"]["metaworld"] and "button-press-v3" in zoo.meta["command"]
    assert zoo.oracle.train_step == 2000 and 0.0 <= zoo.oracle.success_rate <= 1.0
    records = [json.loads(line) for line in (out / "evals.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["phase"] == "screen"] == [1000, 2000]
    assert all(r["metric"] == "success_rate" and r["success_rate"] == r["value"] for r in records)
    oracle = load_oracle(out)
    action, _ = oracle.model.predict(oracle.model.observation_space.sample(), deterministic=False)
    assert action.shape == (4,)
    result = runner.invoke(app, ["oracle", "eval", str(out), "--policy", "oracle", "--episodes", "2"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "sac-step2000-oracle" in result.output and "stochastic" in result.output
    result = runner.invoke(app, ["oracle", "pack", str(out), "--out", str(tmp_path / "packed")], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert load_zoo(tmp_path / "packed").oracle.id == "sac-step2000-oracle"
    # 2,000 steps reach no target: the zoo keeps the nearest checkpoints and says they are off target
    assert zoo.get("0.5").within_tolerance is False and zoo.oracle.within_tolerance is False
    # every entry was checked on 2 held-out episodes (block 0 first, then fresh blocks for later candidates)
    heldout = [r for r in records if r["phase"] == "heldout"]
    assert heldout and all(r["episodes"] == 2 and r["block"] in (0, 1, 2) for r in heldout)
    assert zoo.meta["evaluation"]["heldout_episodes"] == 2 and zoo.meta["evaluation"]["heldout_env_seeds_from"] == 70_000
    for e in zoo.entries:
        assert e.heldout_episodes == 2 and e.heldout_rate in (0.0, 0.5, 1.0) and e.on_target is not None
    assert any("below the bar 0.95" in w for w in zoo.meta["warnings"])
    result = runner.invoke(app, ["oracle", "eval", str(out), "--policy", "0.7"])
    assert_user_error(result, "no policy '0.7'")
