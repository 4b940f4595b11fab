"""Oracle training on Pendulum-v1 (tiny budgets): zoo.json, checkpoints, eval log, resume, pack."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from pplkit.errors import PplkitError
from pplkit.oracle.card import card_text
from pplkit.oracle.pack import pack_zoo, strip_optimizer
from pplkit.oracle.train import TrainConfig, load_config_file, read_run, train_oracle
from pplkit.oracle.zoo import load_zoo
from pplkit.oracle.zoo_models import load_oracle, load_policy_model
from pplkit.storage.checksums import file_sha256

pytestmark = pytest.mark.slow  # SAC training runs

TINY = dict(env="Pendulum-v1", seed=0, net=(32, 32), learning_starts=200, eval_every=500, eval_episodes=3,
            confirm_episodes=4, checkpoint_every=500)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("oracle") / "run"
    # -5000 is below any Pendulum return (kept at the first evaluation); 0 is above all of them
    train_oracle(TrainConfig(steps=1500, milestones=(-5000.0, 0.0), **TINY), out)
    return out


def test_zoo_lists_the_milestone_and_the_oracle(run_dir):
    zoo = load_zoo(run_dir)
    assert [(e.role, e.train_step, e.milestone) for e in zoo.entries] == [("milestone", 500, -5000.0), ("oracle", 1500, None)]
    milestone, oracle = zoo.entries
    assert milestone.id == "sac-step500-ret-5000" and oracle.id == "sac-step1500-oracle"
    assert zoo.get("-5000") == milestone and zoo.get("oracle") == oracle
    for e in zoo.entries:
        assert e.kind == "sac" and e.metric == "mean_return" and e.success_episodes == 4
        assert file_sha256(run_dir / e.path) == e.sha256
    assert zoo.seed == 0 and zoo.env.env_id == "Pendulum-v1"
    assert zoo.meta["versions"]["stable_baselines3"] and zoo.meta["versions"]["pplkit"]
    assert zoo.meta["config"]["net"] == [32, 32] and zoo.meta["train_steps_done"] == 1500
    assert zoo.meta["config"]["threads"] == 1 and zoo.meta["learn_seconds"] > 0
    assert zoo.meta["evaluation"]["policy"].startswith("stochastic")


def test_eval_log_has_every_evaluation(run_dir):
    records = [json.loads(line) for line in (run_dir / "evals.jsonl").read_text().splitlines()]
    # screens at every evaluation; then selection confirms the first screen over -5000 (none reaches 0)
    # and the final model, the oracle of an env without a success signal
    assert [(r["step"], r["phase"]) for r in records] == [
        (500, "screen"), (1000, "screen"), (1500, "screen"), (500, "confirm"), (1500, "confirm")]
    zoo = load_zoo(run_dir)
    assert zoo.entries[0].success_rate == records[3]["value"]  # the confirmed value is the one recorded
    assert zoo.entries[1].success_rate == records[4]["value"]
    assert zoo.meta["selection"]["rule"] == "first-over" and zoo.meta["selection"]["checkpoints_saved"] == 3
    assert all(e.within_tolerance is None for e in zoo.entries)  # returns have no tolerance
    for r in records:
        assert r["episodes"] == (3 if r["phase"] == "screen" else 4)
        assert r["value"] == r["mean_return"] and -2000 < r["value"] < 0


def test_select_checks_a_finished_run_on_held_out_episodes_and_reuses_what_it_measured(run_dir, tmp_path):
    import shutil

    from typer.testing import CliRunner

    from pplkit.cli.app import app

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    before = (run / "evals.jsonl").read_text().splitlines()
    result = CliRunner().invoke(app, ["oracle", "select", str(run), "--heldout-episodes", "3"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    heldout = records[len(before):]
    # no screen or confirm is repeated: only the two chosen checkpoints are measured, on block 0
    assert [(r["step"], r["phase"], r["block"], r["episodes"]) for r in heldout] == [
        (500, "heldout", 0, 3), (1500, "heldout", 0, 3)]
    zoo = load_zoo(run)
    milestone, oracle = zoo.entries
    assert milestone.heldout_rate == heldout[0]["value"] and oracle.heldout_rate == heldout[1]["value"]
    assert milestone.on_target == (heldout[0]["value"] >= -5000.0) and oracle.on_target is True
    assert milestone.success_rate == load_zoo(run_dir).entries[0].success_rate  # the confirmed value stays
    assert zoo.meta["evaluation"]["heldout_env_seeds_from"] == 70_000
    assert read_run(run)["commands"][-1].startswith("pplkit oracle select")
    # the same settings again: the held-out values are in run.json, nothing is measured
    result = CliRunner().invoke(app, ["oracle", "select", str(run), "--heldout-episodes", "3"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert len((run / "evals.jsonl").read_text().splitlines()) == len(records)
    assert load_zoo(run).entries == zoo.entries


def test_select_refuses_a_folder_that_is_not_a_finished_run(tmp_path):
    from pplkit.oracle.reselect import reselect_run

    with pytest.raises(PplkitError, match="not a run folder|run.json|pplkit oracle train"):
        reselect_run(tmp_path)


def test_checkpoints_load_and_act(run_dir):
    oracle = load_oracle(run_dir)
    assert oracle.id == "sac-step1500-oracle" and oracle.env.env_id == "Pendulum-v1"
    assert oracle.alpha == pytest.approx(float(oracle.model.log_ent_coef.detach().exp()))
    assert 0 < oracle.alpha < 1  # auto entropy tuning has moved α = exp(0) = 1 down
    assert not oracle.model.policy.training and oracle.model.device.type == "cpu"
    obs = np.zeros((5, 3), dtype=np.float32)
    action, _ = oracle.model.predict(obs, deterministic=True)
    assert action.shape == (5, 1) and np.all(np.abs(action) <= 2.0)
    q1, q2 = oracle.model.critic(torch.as_tensor(obs), torch.zeros(5, 1))
    assert q1.shape == (5, 1) and q2.shape == (5, 1)
    model, entry = load_policy_model(run_dir, "-5000")
    assert entry.train_step == 500
    plain = SAC.load(run_dir / entry.path)  # plain SB3 loads them too
    assert plain.num_timesteps == 500
    bare = load_oracle(run_dir / entry.path)
    assert bare.env is None and bare.sha256 == entry.sha256


def test_checksum_mismatch_is_refused(run_dir, tmp_path):
    import shutil

    copy = tmp_path / "zoo"
    shutil.copytree(run_dir, copy)
    path = copy / load_zoo(copy).oracle.path
    with open(path, "ab") as fh:
        fh.write(b"x")
    with pytest.raises(PplkitError, match="sha256"):
        load_oracle(copy)


def test_pack_strips_optimizer_and_keeps_the_policy(run_dir, tmp_path):
    zoo, sizes = pack_zoo(run_dir, tmp_path / "packed")
    assert [e.id for e in zoo.entries] == [e.id for e in load_zoo(run_dir).entries]
    for before, after in sizes.values():
        assert after < 0.7 * before
    original, packed = load_oracle(run_dir), load_oracle(tmp_path / "packed")
    for key, value in original.model.policy.state_dict().items():
        assert torch.equal(value, packed.model.policy.state_dict()[key])
    assert packed.alpha == original.alpha
    with zipfile.ZipFile(packed.path) as z:
        state = torch.load(z.open("actor.optimizer.pth"), weights_only=True)
    assert state["state"] == {} and state["param_groups"]
    # SB3 itself loads it, optimizers included (set_parameters with exact_match)
    assert SAC.load(packed.path).actor.optimizer.state_dict()["state"] == {}
    assert (tmp_path / "packed" / "evals.jsonl").is_file()
    with pytest.raises(PplkitError, match="already holds a zoo"):
        pack_zoo(run_dir, tmp_path / "packed")
    with pytest.raises(PplkitError, match="not an SB3 checkpoint"):
        (tmp_path / "junk.zip").write_bytes(b"not a zip")
        strip_optimizer(tmp_path / "junk.zip", tmp_path / "out.zip")


def test_evaluation_schedule_does_not_change_training(tmp_path):
    """Evaluation draws from its own generator (docs/ORACLE.md, Evaluation): a new schedule → the same weights."""
    base = dict(TINY, steps=600, checkpoint_every=10_000, milestones=(-5000.0,))
    a = train_oracle(TrainConfig(**{**base, "eval_every": 200}), tmp_path / "a")
    b = train_oracle(TrainConfig(**{**base, "eval_every": 600, "eval_episodes": 1}), tmp_path / "b")
    wa, wb = load_oracle(a.folder).model.policy.state_dict(), load_oracle(b.folder).model.policy.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_dense_checkpoints_are_saved_up_to_dense_until_only(tmp_path):
    base = dict(TINY, steps=1000, checkpoint_every=10_000, milestones=(-5000.0,), dense_every=100)
    train_oracle(TrainConfig(**{**base, "dense_until": 600}), tmp_path / "window")
    steps = [cp["step"] for cp in read_run(tmp_path / "window")["checkpoints"]]
    assert steps == [100, 200, 300, 400, 500, 600, 1000]  # 500 and 1000 are evaluations, the rest dense
    train_oracle(TrainConfig(**base), tmp_path / "whole")
    assert [cp["step"] for cp in read_run(tmp_path / "whole")["checkpoints"]] == list(range(100, 1001, 100))
    with pytest.raises(PplkitError, match="dense-until"):
        TrainConfig(**{**base, "dense_until": 0})


def test_training_writes_nothing_outside_its_run_folder(tmp_path, monkeypatch):
    """SB3's default logger would make an empty ``SB3-<time>`` folder in the temp directory per run."""
    import tempfile

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    train_oracle(TrainConfig(**dict(TINY, steps=300, checkpoint_every=10_000, milestones=(-5000.0,))), tmp_path / "run")
    assert list(temp.iterdir()) == []


def test_resume_after_sigkill_keeps_milestones(tmp_path):
    out = tmp_path / "run"
    code = (
        "import torch; torch.set_num_threads(1)\n"
        "from pplkit.oracle.train import TrainConfig, train_oracle\n"
        f"options = {dict(TINY, checkpoint_every=400, eval_every=300)!r}\n"
        f"train_oracle(TrainConfig(steps=100000, milestones=(-5000.0, 0.0), **options), {str(out)!r})\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    try:
        while time.time() < deadline:  # kill once the first resume checkpoint is in run.json
            if (out / "run.json").is_file() and (json.loads((out / "run.json").read_text()).get("resume") or {}).get("step"):
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.2)
        else:
            pytest.fail("no resume checkpoint within 120 s")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    killed = read_run(out)
    at = killed["resume"]["step"]  # 400 unless the poll was slow
    assert not killed["finished"] and at % 400 == 0 and at >= 400
    screened = {cp["step"]: cp["screen"] for cp in killed["checkpoints"]}
    assert screened[300] is not None  # screened at step 300, before the resume checkpoint
    total = at + 600
    zoo = train_oracle(None, out, resume=True, steps=total)
    kept = zoo.get("-5000")
    assert kept.train_step == 300 and read_run(out)["checkpoints"][0]["screen"] == screened[300]
    assert zoo.oracle.train_step == total and zoo.meta["train_steps_done"] == total
    run = read_run(out)
    assert run["finished"] and run["attempt"] == 1
    records = [json.loads(line) for line in (out / "evals.jsonl").read_text().splitlines()]
    resumed = [r["step"] for r in records if r["attempt"] == 1 and r["phase"] == "screen"]
    # continued from the checkpoint, not from 0; the final model is screened too where no evaluation fell on it
    assert resumed == [s for s in range(300, total + 1, 300) if s > at] + ([total] if total % 300 else [])
    # a finished run resumed without more steps is left as it is
    assert train_oracle(None, out, resume=True).oracle == zoo.oracle


def test_config_file(tmp_path):
    path = tmp_path / "oracle.toml"
    path.write_text('task = "button-press-v3"\nsteps = 5000\nnet = [64, 64]\neval-every = 1000\nmilestones = [0.2, 0.5]\n')
    assert load_config_file(path) == {"env": "button-press-v3", "steps": 5000, "net": (64, 64), "eval_every": 1000,
                                      "milestones": (0.2, 0.5)}
    path.write_text("eval_evry = 10\n")
    with pytest.raises(PplkitError, match="did you mean 'eval-every'"):
        load_config_file(path)
    path.write_text('steps = "many"\n')
    with pytest.raises(PplkitError, match="steps = 'many' is not an integer"):
        load_config_file(path)
    path.write_text("steps = [\n")
    with pytest.raises(PplkitError, match="not valid TOML"):
        load_config_file(path)


def test_resumed_run_equals_an_uninterrupted_one(tmp_path):
    """The resume checkpoint (no pickle: pplkit.oracle.resume) holds weights, optimizers, buffer, RNGs,
    the env's state and last observation: on Pendulum a run stopped and resumed gives the same weights."""
    cfg = dict(TINY, eval_every=300, eval_episodes=2, confirm_episodes=2, checkpoint_every=400, milestones=(-5000.0,))
    a = train_oracle(TrainConfig(steps=700, **cfg), tmp_path / "a")
    train_oracle(TrainConfig(steps=400, **cfg), tmp_path / "b", command="pplkit oracle train --steps 400")
    pointer = read_run(tmp_path / "b")["resume"]
    assert pointer["exact"] and sorted(p.suffix for p in (tmp_path / "b" / "resume").iterdir()) == [".json", ".npz", ".npz", ".pt"]
    b = train_oracle(None, tmp_path / "b", resume=True, steps=700, command="pplkit oracle train --resume --steps 700")
    # the zoo (and its card) keep every invocation, in order, not only the last
    assert b.meta["commands"] == ["pplkit oracle train --steps 400", "pplkit oracle train --resume --steps 700"]
    assert "pplkit oracle train --steps 400\npplkit oracle train --resume --steps 700" in card_text(b.folder)
    wa, wb = load_oracle(a.folder).model.policy.state_dict(), load_oracle(b.folder).model.policy.state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_checkpoints_of_the_pickled_format_are_refused(tmp_path):
    out = tmp_path / "run"
    train_oracle(TrainConfig(steps=300, **dict(TINY, eval_every=300, checkpoint_every=300, milestones=(-5000.0,))), out)
    run = read_run(out)
    run["resume"] = {"step": 300, "model": "resume/step00000300.zip", "buffer": "resume/step00000300-buffer.pkl",
                     "rng": "resume/step00000300-rng.pt"}
    run["finished"] = False
    (out / "run.json").write_text(json.dumps(run))
    with pytest.raises(PplkitError, match="older pplkit"):
        train_oracle(None, out, resume=True, steps=600)


def test_fused_adam_is_an_option_and_checkpoints_stay_plain_json(tmp_path):
    zoo = train_oracle(TrainConfig(steps=300, milestones=(-5000.0,), fused_adam=True, **TINY), tmp_path / "run")
    with zipfile.ZipFile(tmp_path / "run" / zoo.oracle.path) as z:
        data = json.loads(z.read("data"))
    assert data["policy_kwargs"]["optimizer_kwargs"] == {"fused": True}
    oracle = load_oracle(tmp_path / "run")  # the no-pickle loader rebuilds it
    assert oracle.model.policy.actor is not None and zoo.meta["config"]["fused_adam"] is True


def test_select_opens_no_checkpoint_outside_the_run_folder(run_dir, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    data = json.loads((run / "run.json").read_text())
    for cp in data["checkpoints"]:
        cp["path"] = "../../outside.zip"
        cp["heldout"] = {}
    (run / "run.json").write_text(json.dumps(data))
    from pplkit.oracle.reselect import reselect_run

    with pytest.raises(PplkitError, match="outside.zip.*'..' would leave the run folder"):
        reselect_run(run, heldout_episodes=2)
