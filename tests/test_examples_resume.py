"""The examples' ``--resume``: a run killed after an evaluation and resumed ends exactly where an uninterrupted one does.

Each case trains 2N steps with an evaluation every N three times, in this process (the scripts'
``main`` with ``sys.argv`` set): straight to 2N; to N, where the "kill" is an exception raised
right after the step-N resume state is written (what a SIGKILL there leaves: that state and the
metrics lines up to N; tests/fixtures_examples.py), after which a line of a later step and a
torn line are appended to metrics.jsonl (what a kill after a metrics line and before its state
leaves); then ``--resume`` to 2N. The final weights must be equal bit for bit and the metrics
lines equal but for the timing fields. Covered: CPL resumed before its cloning → preference
switch (the resumed process swaps the optimizer) and after it, in the middle of the
learning-rate ramp (the swapped optimizer and its scheduler are the ones restored); SFT; PPL;
P-IQL inside its IQL phase and inside its reward-model phase.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pplkit.export import export_hdf5
from pplkit.export.config import ExportConfig
from tests.fixtures_dataset import write_dataset_files
from tests.fixtures_examples import load_example, train

TIMING = ("steps_per_s", "steps_per_cpu_s")  # the fields of a metrics line that depend on the clock


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("resume")
    files = write_dataset_files(folder / "src", length=8, n_segments=16)  # Pendulum, with policy labels
    export_hdf5(ExportConfig(), files.labels_path, folder / "dataset.h5")
    return folder / "dataset.h5"


def metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def untimed(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in line.items() if k not in TIMING} for line in lines]


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)


CASES = {  # name: (script, arguments); every case runs 8 steps with an evaluation every 4, the kill at 4
    "cpl-switch-after-resume": ("train_cpl", ["--bc-steps", "6", "--lr-warmup", "0.5", "--eval-episodes", "1",
                                              "--eval-envs", "1"]),
    "cpl-resumed-mid-warmup": ("train_cpl", ["--bc-steps", "2", "--lr-warmup", "0.8", "--bc-weight", "0.1"]),
    "sft": ("train_cpl", ["--sft", "--bc-steps", "2"]),
    "ppl": ("train_ppl", ["--bc-steps", "2", "--lr-warmup", "0.5"]),
    "piql-in-iql": ("train_piql", ["--reward-steps", "2"]),
    "piql-in-reward-fit": ("train_piql", ["--reward-steps", "6"]),
}


@pytest.mark.slow  # trains an example
@pytest.mark.parametrize("case", list(CASES))
def test_a_killed_and_resumed_run_ends_where_an_uninterrupted_one_does(dataset, tmp_path, monkeypatch, capsys, case):
    script, extra = CASES[case]
    base = ["--dataset", str(dataset), "--steps", "8", "--eval-every", "4", "--batch-size", "8", "--hidden", "16",
            "--log-every", "2", "--eval-episodes", "0", *extra]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    train(monkeypatch, script, [*base, "--out", str(straight)])
    train(monkeypatch, script, [*base, "--out", str(killed)], kill_at=4)
    assert [m["step"] for m in metrics(killed)] == [4]
    assert not (killed / "actor.pt").exists()
    with open(killed / "metrics.jsonl", "a") as f:  # a kill after a metrics line, before its state; then mid-line
        f.write(json.dumps({**metrics(straight)[0], "step": 6}) + "\n" + '{"step": 8, "heldout_acc')
    capsys.readouterr()
    train(monkeypatch, script, [*base, "--out", str(killed), "--resume"])
    out = capsys.readouterr().out.splitlines()
    assert f"resumed {killed} at step 4" in out
    logged = [line.split(":")[0] for line in out if line.startswith("step ")]
    assert logged == ["step 6", "step 8"]  # training went on from step 5: steps 2 and 4 were not trained again

    for name in ("actor.pt", "actor_step8.pt", "actor_step4.pt"):
        want, got = weights(straight / name), weights(killed / name)
        assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want), (case, name)
    assert untimed(metrics(killed)) == untimed(metrics(straight))
    assert [m["step"] for m in metrics(killed)] == [4, 8]
    # the whole resume state too: every network and optimizer moment, the RNGs, the step
    a, b = weights(straight / "resume.pt"), weights(killed / "resume.pt")
    assert a["step"] == b["step"] == 8 and a["numpy_rng"] == b["numpy_rng"] and torch.equal(a["torch_rng"], b["torch_rng"])
    assert a["values"] == b["values"] and a["state_dicts"].keys() == b["state_dicts"].keys()
    for name, state in a["state_dicts"].items():
        assert_same_state(state, b["state_dicts"][name], name)


def assert_same_state(a, b, where: str) -> None:
    """Nested state_dicts equal, tensors bit for bit."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            assert_same_state(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_state(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


@pytest.mark.slow  # trains an example
def test_cpl_resumed_after_the_switch_restores_the_preference_optimizer(dataset, tmp_path, monkeypatch):
    """The state written after CPL's switch is that of the fresh Adam and its ramp: step counts from the switch."""
    base = ["--dataset", str(dataset), "--steps", "8", "--eval-every", "4", "--batch-size", "8", "--hidden", "16",
            "--eval-episodes", "0", "--bc-steps", "2", "--lr-warmup", "0.5", "--out", str(tmp_path / "run")]
    train(monkeypatch, "train_cpl", base, kill_at=4)
    state = weights(tmp_path / "run" / "resume.pt")
    assert state["values"] == {"switched": True}
    # the preference optimizer made steps 3 and 4: Adam's step count 2; LambdaLR's ramp over round(0.5 · 6) = 3
    # steps is at its third value, lr = 1e-4 · 3/3 (the cloning optimizer's would be 4 steps)
    assert all(float(s["step"]) == 2.0 for s in state["state_dicts"]["optim"]["state"].values())
    assert state["state_dicts"]["schedule"]["last_epoch"] == 2
    assert state["state_dicts"]["optim"]["param_groups"][0]["lr"] == pytest.approx(1e-4)


def plain(value) -> bool:
    """Only dicts, lists, tuples, strings, numbers, None and tensors: what weights_only loading admits."""
    if isinstance(value, dict):
        return all(isinstance(k, (str, int)) and plain(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return all(plain(v) for v in value)
    return value is None or isinstance(value, (str, int, float, bool, torch.Tensor))


def test_save_and_restore_round_trip_rngs_counters_and_values(tmp_path, capsys):
    common, cpl = load_example("common"), load_example("train_cpl")
    args = cpl.Args(dataset="d.h5", out=str(tmp_path / "run"), steps=20, eval_episodes=1)
    run = common.Run(args.out, args, obs_dim=3, act_dim=2)
    torch.manual_seed(1)
    net = torch.nn.Linear(3, 2)
    optim = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.ones(3)).sum().backward()
    optim.step()
    rng = np.random.default_rng(5)
    rng.integers(0, 10, size=7)
    run.start, run.cpu_start = run.start - 10.0, run.cpu_start - 8.0  # as if 10 s (8 CPU s) had gone by
    run.eval_seconds, run.eval_cpu_seconds, run.data_rate = 4.5, 4.0, 0.25  # 4.5 s (4 CPU s) of them evaluating
    run.record(10, common.Actor(3, 2, 4), {"heldout_accuracy": 0.5, "return": -3.0, "success_rate": 0.0,
                                            "normalized_score": None})
    run.save(10, rng, net=net, optim=optim, switched=True, phase="cpl")
    want_numpy, want_torch = rng.random(4), torch.rand(4)  # the draws after the state

    state = torch.load(tmp_path / "run" / "resume.pt", weights_only=True)
    assert plain(state) and state["step"] == 10 and state["format"] == common.RESUME_FORMAT
    assert common.saved_step(tmp_path / "run") == 10

    resumed = common.Run(args.out, dataclasses.replace(args, resume=True), obs_dim=3, act_dim=2)
    assert resumed.resumed == {"step": 10, "switched": True, "phase": "cpl"}
    net2 = torch.nn.Linear(3, 2)
    optim2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    rng2 = np.random.default_rng(99)
    torch.manual_seed(99)
    restored_at = time.perf_counter()
    assert resumed.restore(rng2, net=net2, optim=optim2, switched=True, phase="cpl") == 10
    assert np.array_equal(rng2.random(4), want_numpy) and torch.equal(torch.rand(4), want_torch)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), net2.parameters()))
    assert torch.equal(optim2.state_dict()["state"][0]["exp_avg"], optim.state_dict()["state"][0]["exp_avg"])
    assert (resumed.eval_seconds, resumed.eval_cpu_seconds, resumed.data_rate) == (4.5, 4.0, 0.25)
    # the training rates go on from the run's own time: 10 steps in the W seconds the first process had run
    # (10 s and then some) less its 4.5 s of evaluation, plus the time since the restore
    wall = state["counters"]["wall_seconds"]
    assert wall >= 10.0 and state["counters"]["cpu_seconds"] >= 8.0
    rate, since = resumed.steps_per_second(10), time.perf_counter() - restored_at
    assert 10 / (wall - 4.5 + since) <= rate <= 10 / (wall - 4.5)
    assert resumed.last_metrics["return"] == -3.0  # the last evaluation, printed at the end
    resumed.finish(common.Actor(3, 2, 4))
    assert capsys.readouterr().out.splitlines()[-1] == "eval over 1 episodes: return -3.00, success rate 0.00"
    # a new run in the folder removes the old state, so that no later --resume continues it with other arguments
    common.Run(args.out, dataclasses.replace(args, steps=30), obs_dim=3, act_dim=2)
    assert common.saved_step(tmp_path / "run") is None and (tmp_path / "run" / "metrics.jsonl").read_text() == ""
    assert "held a resume state at step 10; starting over" in capsys.readouterr().out


@pytest.mark.slow  # trains an example
def test_resume_refuses_a_run_trained_on_another_content_of_its_dataset(dataset, tmp_path, monkeypatch, capsys):
    """The dataset rebuilt at the same path (a retrained zoo): the state trained on the old one is not continued."""
    import h5py

    path = tmp_path / "dataset.h5"
    shutil.copyfile(dataset, path)
    out = tmp_path / "run"
    base = ["--dataset", str(path), "--steps", "8", "--eval-every", "4", "--batch-size", "8", "--hidden", "16",
            "--eval-episodes", "0", "--out", str(out)]
    train(monkeypatch, "train_cpl", base, kill_at=4)
    with h5py.File(dataset, "r") as f:
        old = f.attrs["content_sha256"]
    assert json.loads((out / "config.json").read_text())["dataset_sha256"] == old
    other = write_dataset_files(tmp_path / "other", length=8, n_segments=16, seed=5)  # same shapes, other values
    export_hdf5(ExportConfig(), other.labels_path, tmp_path / "other.h5")
    os.replace(tmp_path / "other.h5", path)
    with h5py.File(path, "r") as f:
        new = f.attrs["content_sha256"]
    assert new != old
    capsys.readouterr()
    module = load_example("train_cpl")
    monkeypatch.setattr(sys, "argv", ["train_cpl", *base, "--resume"])
    with pytest.raises(SystemExit) as exit_info:
        module.main()
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines() == [
        f"error: --resume: the run in {out} (config.json) was trained on another dataset (content_sha256 {old[:12]}, "
        f"{path} has {new[:12]}) — run without --resume to start over on this one"]
    assert [m["step"] for m in metrics(out)] == [4] and common_step(out) == 4  # refused before anything was touched


@pytest.mark.slow  # trains an example
@pytest.mark.parametrize("setup, argv, message", [
    ("none", ["--resume"], "error: --resume: {out} holds no resume state (resume.pt, written at every evaluation) — "
                           "run without --resume to start there"),
    ("killed", ["--resume", "--steps", "12", "--seed", "3"],
     "error: --resume: the run in {out} (config.json) has other arguments: --steps 8 (given 12); --seed 0 (given 3) — "
     "give its arguments, or another --out to start a new run"),
    ("killed", ["--resume", "--out", ""], "error: --resume needs --out: the folder of the run to continue"),
])
def test_resume_refuses_a_folder_without_state_or_with_other_arguments(dataset, tmp_path, monkeypatch, capsys, setup,
                                                                       argv, message):
    out = tmp_path / "run"
    base = ["--dataset", str(dataset), "--steps", "8", "--eval-every", "4", "--batch-size", "8", "--hidden", "16",
            "--eval-episodes", "0", "--out", str(out)]
    if setup == "killed":
        train(monkeypatch, "train_cpl", base, kill_at=4)
    capsys.readouterr()
    module = load_example("train_cpl")
    monkeypatch.setattr(sys, "argv", ["train_cpl", *base, *argv])  # a later option wins
    with pytest.raises(SystemExit) as exit_info:
        module.main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [message.format(out=out)]
    if setup == "killed":  # refused before anything was touched
        assert [m["step"] for m in metrics(out)] == [4] and common_step(out) == 4


def common_step(out: Path) -> int | None:
    return load_example("common").saved_step(out)


@pytest.mark.slow  # trains an example
def test_a_run_killed_after_its_last_evaluation_only_finishes_on_resume(dataset, tmp_path, monkeypatch, capsys):
    """The state of the last step (killed before actor.pt): --resume trains nothing and writes the final weights."""
    base = ["--dataset", str(dataset), "--steps", "8", "--eval-every", "4", "--batch-size", "8", "--hidden", "16",
            "--eval-episodes", "1", "--eval-envs", "1", "--out", str(tmp_path / "run")]
    train(monkeypatch, "train_ppl", base, kill_at=8)
    assert not (tmp_path / "run" / "actor.pt").exists()
    before = (tmp_path / "run" / "metrics.jsonl").read_text()
    capsys.readouterr()
    train(monkeypatch, "train_ppl", [*base, "--resume"])
    out = capsys.readouterr().out.splitlines()
    assert not any(line.startswith(("step ", "eval at step")) for line in out)
    final = metrics(tmp_path / "run")[-1]["final_heldout"]
    assert out[-1] == f"eval over 1 held-out episodes: {load_example('common').describe(final)}"
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == before
    final, last = weights(tmp_path / "run" / "actor.pt"), weights(tmp_path / "run" / "actor_step8.pt")
    assert all(torch.equal(final[k], last[k]) for k in last)


@pytest.mark.slow  # trains an example
def test_a_run_sigkilled_mid_run_resumes_to_the_same_weights(dataset, tmp_path):
    """A real process, SIGKILLed at whatever moment follows its third resume state (maybe mid-write), then resumed."""
    import signal
    import subprocess

    common = load_example("common")
    script = Path(common.__file__).with_name("train_cpl.py")
    argv = [sys.executable, str(script), "--dataset", str(dataset), "--steps", "3000", "--eval-every", "100",
            "--batch-size", "8", "--hidden", "16", "--eval-episodes", "0", "--log-every", "3000", "--bc-steps", "1500"]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    done = subprocess.run([*argv, "--out", str(straight)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    proc = subprocess.Popen([*argv, "--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while (common.saved_step(killed) or 0) < 300 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    step = common.saved_step(killed)
    assert step is not None and 300 <= step < 3000, step  # killed mid-run, after a state was written
    resumed = subprocess.run([*argv, "--out", str(killed), "--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed {killed} at step {step}" in resumed.stdout
    want, got = weights(straight / "actor.pt"), weights(killed / "actor.pt")
    assert all(torch.equal(want[k], got[k]) for k in want)
    assert untimed(metrics(killed)) == untimed(metrics(straight)) and len(metrics(killed)) == 30
