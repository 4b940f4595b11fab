"""``pplkit record``: policy labels checked against the checkpoints, determinism, resume after SIGKILL."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.envs import describe_env, episode_goal, make_env, step_success
from pplkit.errors import PplkitError
from pplkit.oracle.zoo import load_zoo
from pplkit.oracle.zoo_models import load_sac
from pplkit.record.behaviours import behaviour_from_model, callable_behaviour, random_behaviour, zoo_behaviours
from pplkit.record.config import RecordConfig
from pplkit.record.journal import journal_dir
from pplkit.record.recorder import record_rollouts
from pplkit.record.seeding import episode_streams
from pplkit.storage.checksums import array_sha256, file_sha256
from pplkit.storage.rollouts import read_rollouts
from tests.fixtures_zoo import make_zoo

# The recorder's own logic (determinism, steps mode, resume, the Python API, its refusals) runs in
# the fast lane on Pendulum-v1 with untrained tiny SACs and a few short episodes; the Meta-World
# recording and the SIGKILLed subprocess are marked slow.

runner = CliRunner()
LOG2 = math.log(2.0)  # Pendulum's Box is [-2, 2]: log |d a_env / d a_unit| per dimension


def error_lines(result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("error:")]


def arrays_sha(r) -> dict[str, str]:
    return {name: array_sha256(a) for name, a in r.to_arrays().items()}


def config(*policies: str, **options) -> RecordConfig:
    """A recording's config: ``policies`` (default ``random``) and the given options."""
    return RecordConfig(policies=policies or ("random",), **options)


@pytest.fixture(scope="module")
def zoo(tmp_path_factory):
    """A Pendulum zoo: milestones 0.2 and 0.5 and an oracle (three different tiny SACs)."""
    return make_zoo(tmp_path_factory.mktemp("zoo"), "Pendulum-v1", milestones=(0.2, 0.5))


@pytest.fixture(scope="module")
def sac_file(zoo, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "sac.h5"
    result = runner.invoke(app, ["record", "--zoo", str(zoo.folder), "--policies", "0.5", "--episodes", "3",
                                 "--max-episode-steps", "40", "--num-envs", "2", "--seed", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_sac_log_probs_match_the_checkpoint(zoo, sac_file):
    r = read_rollouts(sac_file)
    entry = zoo.get("0.5")
    assert r.policy_ids() == [entry.id] and r.policies[0].kind == "sac"
    assert r.policies[0].checkpoint_sha256 == entry.sha256 == file_sha256(zoo.checkpoint_path(entry))
    assert r.policies[0].train_step == entry.train_step and np.isnan(r.policies[0].noise_sigma)
    assert r.n_episodes == 3 and r.n_steps == 120 and np.all(r.episode_length == 40)
    # independent recomputation: load the zip, SB3's get_action_dist_params + log_prob
    model = load_sac(zoo.checkpoint_path(entry))
    with torch.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(r.observations))
        unit = torch.as_tensor(model.policy.scale_action(r.actions))
        sb3 = model.actor.action_dist.proba_distribution(mean, log_std).log_prob(unit).numpy()
    np.testing.assert_allclose(r.log_prob, sb3 - LOG2, atol=1e-4)
    np.testing.assert_allclose(r.dist_mean, mean.numpy(), atol=1e-5)
    np.testing.assert_allclose(r.dist_log_std, log_std.numpy(), atol=1e-5)
    assert np.all(np.abs(r.actions) <= 2.0)
    # per-episode bookkeeping: gymnasium env, so the reset seed is stored and replays the episode
    seeds = [episode_streams(3, entry.id, k)[0] for k in range(3)]
    np.testing.assert_array_equal(r.episode_seed, seeds)
    env = make_env(r.env)
    for i in range(3):
        sl = r.episode_slice(i)
        obs, _ = env.reset(seed=int(r.episode_seed[i]))
        np.testing.assert_array_equal(obs.astype(np.float32), r.observations[sl][0])
        rewards = [env.step(a)[1] for a in r.actions[sl]]
        np.testing.assert_allclose(rewards, r.rewards[sl], rtol=1e-6)
    np.testing.assert_allclose(r.episode_return, [r.rewards[r.episode_slice(i)].sum() for i in range(3)], rtol=1e-5)
    assert r.goal is None and not r.has_success and r.episode_truncated.all() and not r.episode_terminated.any()


def test_validate_passes_on_the_output(sac_file):
    result = runner.invoke(app, ["validate", str(sac_file)])
    assert result.exit_code == 0 and "ok" in result.output, result.output
    assert not journal_dir(sac_file).exists()


def test_two_policies_gaussian_noise_ids_per_episode_and_step(zoo, tmp_path):
    out = tmp_path / "two.h5"
    result = runner.invoke(app, ["record", "--zoo", str(zoo.folder), "--policies", "0.2,oracle", "--kind", "gaussian-noise",
                                 "--noise", "0.3", "--episodes", "2", "--max-episode-steps", "25", "--num-envs", "3",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    r = read_rollouts(out)
    e02, eor = zoo.get("0.2"), zoo.oracle
    assert r.policy_ids() == [f"{e02.id}+gauss0.30", f"{eor.id}+gauss0.30"]
    assert [p.kind for p in r.policies] == ["gaussian-noise"] * 2 and [p.noise_sigma for p in r.policies] == [0.3, 0.3]
    np.testing.assert_array_equal(r.episode_policy, [0, 0, 1, 1])
    np.testing.assert_array_equal(r.policy, np.repeat([0, 1], 50))
    np.testing.assert_allclose(r.dist_log_std, math.log(0.3), atol=1e-7)
    # censored-Gaussian log-probs recomputed from each checkpoint, by hand
    for p, entry in enumerate((e02, eor)):
        rows = r.policy == p
        model = load_sac(zoo.checkpoint_path(entry))
        with torch.no_grad():
            mean, _, _ = model.actor.get_action_dist_params(torch.as_tensor(r.observations[rows]))
        c = torch.tanh(mean).double().numpy()
        np.testing.assert_allclose(r.dist_mean[rows], c, atol=1e-6)
        a = r.actions[rows].astype(np.float64)
        unit = a / 2.0
        phi = np.vectorize(lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2))))
        per_dim = np.where(a >= 2.0, np.log(1 - phi((1 - c) / 0.3)), np.where(
            a <= -2.0, np.log(phi((-1 - c) / 0.3)),
            -0.5 * ((unit - c) / 0.3) ** 2 - math.log(0.3) - 0.5 * math.log(2 * math.pi) - LOG2))
        np.testing.assert_allclose(r.log_prob[rows], per_dim.sum(1), atol=1e-4)


def test_same_seed_identical_arrays_other_seed_differs(zoo):
    behaviours = zoo_behaviours(zoo, ["0.2", "random"], kind="sac")
    kw = dict(episodes=3, max_episode_steps=30, num_envs=2)
    a = record_rollouts(config("0.2", "random", seed=11, **kw), zoo.env, behaviours).rollouts
    b = record_rollouts(config("0.2", "random", seed=11, **kw), zoo.env, behaviours).rollouts
    c = record_rollouts(config("0.2", "random", seed=12, **kw), zoo.env, behaviours).rollouts
    assert arrays_sha(a) == arrays_sha(b)
    assert array_sha256(a.observations) != array_sha256(c.observations)
    assert a.policy_ids() == [zoo.get("0.2").id, "random"]
    np.testing.assert_allclose(a.log_prob[a.policy == 1], -math.log(4.0), rtol=1e-6)


def test_a_shipped_zoo_records_the_same_arrays_wherever_pplkit_is_installed(zoo, tmp_path, monkeypatch):
    """Checkpoint paths inside the data folder are stored as ``pplkit-data:…``, not as this checkout's path."""
    import shutil

    shas, paths = [], []
    for name in ("checkout-a", "elsewhere/checkout-b"):
        data = tmp_path / name / "datasets"
        shutil.copytree(zoo.folder, data / "oracles" / "pendulum")
        monkeypatch.setenv("PPLKIT_DATA", str(data))
        shipped = load_zoo(data / "oracles" / "pendulum")
        r = record_rollouts(config("0.2", episodes=1, seed=5, max_episode_steps=10), shipped.env,
                            zoo_behaviours(shipped, ["0.2"], kind="sac")).rollouts
        shas.append(arrays_sha(r))
        paths.append(r.policies[0].checkpoint_path)
    assert shas[0] == shas[1]
    assert paths[0] == paths[1] and paths[0].startswith("pplkit-data:oracles/pendulum/")
    monkeypatch.setenv("PPLKIT_DATA", str(tmp_path / "checkout-a" / "datasets"))
    outside = record_rollouts(config("0.2", episodes=1, seed=5, max_episode_steps=10), zoo.env,
                              zoo_behaviours(zoo, ["0.2"], kind="sac")).rollouts.policies[0].checkpoint_path
    assert Path(outside).is_absolute() and Path(outside).is_file()


def test_steps_mode_records_whole_episodes(zoo, tmp_path):
    r = record_rollouts(config(steps=70, max_episode_steps=30, num_envs=4), zoo.env,
                        random_behaviour(make_env(zoo.env).action_space), out=tmp_path / "steps.h5").rollouts
    np.testing.assert_array_equal(r.episode_length, [30, 30, 30])  # the first 3 episodes reach 70 steps
    assert read_rollouts(tmp_path / "steps.h5").n_steps == 90


def test_an_interrupted_recording_resumes_to_the_same_file(zoo, tmp_path):
    """Interrupted after 5 of 2 × 6 episodes, then resumed: the file equals an uninterrupted run's, bit for bit."""
    space = make_env(zoo.env).action_space
    behaviours = [*zoo_behaviours(zoo, ["0.5"], kind="gaussian-noise"), random_behaviour(space)]
    cfg = config("0.5", "random", kind="gaussian-noise", episodes=6, max_episode_steps=12, num_envs=2, seed=7)
    clean = record_rollouts(cfg, zoo.env, behaviours, out=tmp_path / "clean.h5")

    class Stop(Exception):
        pass

    def stop_after_five(p) -> None:
        if p.episodes_done == 5:
            raise Stop

    out = tmp_path / "resumed.h5"
    with pytest.raises(Stop):
        record_rollouts(cfg, zoo.env, behaviours, out=out, progress=stop_after_five)
    assert not out.exists() and len(list(journal_dir(out).glob("p*-e*.npz"))) == 5
    with pytest.raises(PplkitError, match="pass --resume to continue it"):
        record_rollouts(cfg, zoo.env, behaviours, out=out)
    with pytest.raises(PplkitError, match=r"different arguments \(seed\)"):
        record_rollouts(dataclasses.replace(cfg, seed=8), zoo.env, behaviours, out=out, resume=True)
    resumed = record_rollouts(cfg, zoo.env, behaviours, out=out, resume=True)
    assert resumed.resumed_episodes == 5 and resumed.recorded_steps == 7 * 12
    assert resumed.content_sha256 == clean.content_sha256
    assert arrays_sha(read_rollouts(out)) == arrays_sha(read_rollouts(tmp_path / "clean.h5"))
    assert not journal_dir(out).exists()


def test_the_config_is_checked_once_when_built():
    """Ranges and cross-field rules refuse a RecordConfig as it is built (the Python API's door too)."""
    with pytest.raises(PplkitError, match="give exactly one of episodes or steps"):
        RecordConfig(policies=("random",))
    with pytest.raises(PplkitError, match="give exactly one of episodes or steps"):
        RecordConfig(policies=("random",), episodes=2, steps=10)
    with pytest.raises(PplkitError, match="no policy given"):
        RecordConfig(policies=(), episodes=2)
    with pytest.raises(PplkitError, match="episodes must be positive, got 0"):
        RecordConfig(policies=("random",), episodes=0)
    with pytest.raises(PplkitError, match="--noise applies to --kind gaussian-noise"):
        RecordConfig(policies=("0.2",), episodes=1, noise=0.1)
    with pytest.raises(PplkitError, match="unknown compression 'none'"):
        RecordConfig(policies=("random",), episodes=1, compression="none")
    cfg = RecordConfig(policies=("scripted",), episodes=1, noise=0.1)  # the scripted expert takes a noise
    assert cfg.sigma == 0.1 and RecordConfig(policies=("random",), steps=5).sigma == 0.3
    with pytest.raises(PplkitError, match="num-envs must be positive, got 0"):
        dataclasses.replace(cfg, num_envs=0)  # a changed copy is built, so checked, again


def test_the_python_api_from_the_package_records_what_the_command_records(tmp_path):
    """``pplkit.record``'s names: resolve_behaviours + record_rollouts give the command's file, bit for bit."""
    from pplkit import record

    cfg = record.RecordConfig(policies=("random",), episodes=2, max_episode_steps=8, seed=4, compression="gzip")
    desc, behaviours, warnings = record.resolve_behaviours(cfg, env="Pendulum-v1")
    assert warnings == [] and [b.record.id for b in behaviours] == ["random"]
    api = record.record_rollouts(cfg, desc, behaviours, out=tmp_path / "api.h5")
    assert isinstance(api, record.RecordResult) and api.rollouts.n_steps == 16
    assert [(s.id, s.episodes, s.steps) for s in api.stats] == [("random", 2, 16)]
    np.testing.assert_allclose(api.rollouts.log_prob, -math.log(4.0), rtol=1e-6)  # uniform on [-2, 2]
    cli = runner.invoke(app, ["record", "--env", "Pendulum-v1", "--policy", "random", "--episodes", "2",
                              "--max-episode-steps", "8", "--seed", "4", "--compression", "gzip",
                              "--out", str(tmp_path / "cli.h5")])
    assert cli.exit_code == 0, cli.output
    assert arrays_sha(read_rollouts(tmp_path / "cli.h5")) == arrays_sha(read_rollouts(tmp_path / "api.h5"))


def _run_record_subprocess(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    code = "from pplkit.cli.app import main; main()"
    return subprocess.Popen([sys.executable, "-c", code, "record", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


@pytest.mark.slow  # a subprocess recording 300 episodes, killed, then resumed
def test_resume_after_sigkill_recovers_every_episode(zoo, tmp_path):
    out = tmp_path / "killed.h5"
    args = ["--zoo", str(zoo.folder), "--policies", "0.2,0.5", "--episodes", "150", "--max-episode-steps", "20",
            "--num-envs", "3", "--seed", "5", "--out", str(out)]
    proc = _run_record_subprocess(args)
    parts = journal_dir(out)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if parts.is_dir() and len(list(parts.glob("p*-e*.npz"))) >= 12:
                break
            time.sleep(0.005)
        assert proc.poll() is None, f"recording ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    journaled = {p.name: dict(np.load(p)) for p in parts.glob("p*-e*.npz")}
    assert 12 <= len(journaled) < 300

    # the journal must not be lost silently, nor resumed with other arguments
    result = runner.invoke(app, ["record", *args])
    assert result.exit_code == 2 and "--resume" in error_lines(result)[0], result.output
    other = [a if a != "5" else "6" for a in args]
    result = runner.invoke(app, ["record", *other, "--resume"])
    assert result.exit_code == 2 and "different arguments (seed)" in error_lines(result)[0], result.output

    result = runner.invoke(app, ["record", *args, "--resume"])
    assert result.exit_code == 0, result.output
    assert f"{len(journaled)} episodes resumed" in " ".join(result.output.split())
    assert not parts.exists()
    resumed = read_rollouts(out)
    assert resumed.n_episodes == 300

    # every episode journaled before the kill is in the output, unchanged
    for name, chunk in journaled.items():
        p, k = int(name[1:4]), int(name[6:13])
        i = p * 150 + k
        assert resumed.episode_policy[i] == p
        np.testing.assert_array_equal(resumed.actions[resumed.episode_slice(i)], chunk["actions"])
        np.testing.assert_array_equal(resumed.log_prob[resumed.episode_slice(i)], chunk["log_prob"])

    # and the whole file equals an uninterrupted run
    zoo_ = load_zoo(zoo.folder)
    clean = record_rollouts(config("0.2", "0.5", episodes=150, max_episode_steps=20, num_envs=3, seed=5), zoo_.env,
                            zoo_behaviours(zoo_, ["0.2", "0.5"]), out=tmp_path / "clean.h5").rollouts
    assert arrays_sha(read_rollouts(tmp_path / "clean.h5")) == arrays_sha(resumed) == arrays_sha(clean)


def test_damaged_journal_chunk_is_recorded_again(zoo, tmp_path):
    space = make_env(zoo.env).action_space
    kw = config(episodes=4, max_episode_steps=15, num_envs=2, seed=2)
    ref = record_rollouts(kw, zoo.env, random_behaviour(space)).rollouts
    out = tmp_path / "d.h5"
    parts = journal_dir(out)
    # fake an interrupted run: a manifest, one good chunk, one truncated chunk, one stale temp
    from pplkit.record.journal import Journal
    from pplkit.record.recorder import recording_manifest

    desc = ref.env
    with Journal.open(out, recording_manifest(desc, [random_behaviour(space)], 4, None, 2, 2), resume=True) as j:
        j.append(0, 0, _episode_arrays(ref, 0))
        (parts / "p000-e0000001.npz").write_bytes(b"PK\x03\x04 truncated")
        (parts / ".p000-e0000002.npz.tmp-999999").write_bytes(b"half")
    result = record_rollouts(kw, zoo.env, random_behaviour(space), out=out, resume=True)
    assert result.resumed_episodes == 1
    assert arrays_sha(read_rollouts(out)) == arrays_sha(ref)


def test_chunks_without_a_manifest_are_never_resumed(zoo, tmp_path):
    # A kill while a finished journal is being removed can leave chunks with no manifest;
    # they may belong to a recording with other arguments, so --resume must not use them.
    space = make_env(zoo.env).action_space
    kw = dict(episodes=4, max_episode_steps=15, num_envs=2)
    ref = record_rollouts(config(seed=2, **kw), zoo.env, random_behaviour(space)).rollouts
    other = record_rollouts(config(seed=9, **kw), zoo.env, random_behaviour(space)).rollouts
    out = tmp_path / "m.h5"
    parts = journal_dir(out)
    parts.mkdir()
    np.savez(parts / "p000-e0000000.npz", **_episode_arrays(other, 0))  # seed 9's episode, no manifest
    result = record_rollouts(config(seed=2, **kw), zoo.env, random_behaviour(space), out=out, resume=True)
    assert result.resumed_episodes == 0
    assert arrays_sha(read_rollouts(out)) == arrays_sha(ref)
    assert not parts.exists()


def _episode_arrays(r, i: int) -> dict[str, np.ndarray]:
    sl = r.episode_slice(i)
    return {
        "observations": r.observations[sl], "actions": r.actions[sl], "rewards": r.rewards[sl],
        "terminations": r.terminations[sl], "truncations": r.truncations[sl], "success": r.success[sl],
        "log_prob": r.log_prob[sl], "dist_mean": r.dist_mean[sl], "dist_log_std": r.dist_log_std[sl],
        "seed": np.int64(r.episode_seed[i]), "return": np.float64(r.episode_return[i]),
        "episode_success": np.bool_(r.episode_success[i]), "terminated": np.bool_(r.episode_terminated[i]),
        "truncated": np.bool_(r.episode_truncated[i]), "final_observation": r.final_observation[i],
        "goal": np.zeros(0, np.float32), "length": np.int64(r.episode_length[i]),
    }


@pytest.mark.slow  # Meta-World
@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")
def test_metaworld_goals_success_and_sac_log_probs(tmp_path):
    import metaworld.policies
    from stable_baselines3 import SAC

    desc = describe_env("button-press-v3")
    replay_env = make_env(desc.with_seed(4))
    scripted = metaworld.policies.SawyerButtonPressV3Policy()
    expert = callable_behaviour(lambda obs: np.stack([scripted.get_action(o.astype(np.float64)) for o in obs]),
                                replay_env.action_space, "scripted-expert")
    model = SAC("MlpPolicy", replay_env, policy_kwargs=dict(net_arch=[16, 16]), buffer_size=10, seed=0, device="cpu")
    sac = behaviour_from_model(model, "sac", policy_id="tiny-sac")
    out = tmp_path / "mw.h5"
    result = record_rollouts(config("scripted-expert", "tiny-sac", episodes=2, max_episode_steps=70, num_envs=2, seed=4),
                             desc, [expert, sac], out=out)
    r = read_rollouts(out)
    assert r.has_success and r.policy_ids() == ["scripted-expert", "tiny-sac"]
    assert r.goal.shape == (4, 3) and len({tuple(g) for g in r.goal}) == 4  # a new goal every episode
    seeds = [episode_streams(4, pid, k)[0] for pid in ("scripted-expert", "tiny-sac") for k in range(2)]
    np.testing.assert_array_equal(r.episode_seed, seeds)  # the seed given to env.unwrapped.seed before reset
    for i in (0, 3):  # replaying from the stored seed gives the same goal and first observation
        replay_env.unwrapped.seed(int(r.episode_seed[i]))
        obs, _ = replay_env.reset()
        np.testing.assert_array_equal(obs.astype(np.float32), r.observations[r.episode_slice(i)][0])
    for i in range(4):  # the goal is the target Meta-World shows in the last 3 observation dims
        np.testing.assert_allclose(r.observations[r.episode_slice(i)][0, -3:], r.goal[i], atol=1e-6)
    np.testing.assert_array_equal(r.episode_success, [True, True, False, False])
    assert [r.success[r.episode_slice(i)].any() for i in range(4)] == list(r.episode_success)
    assert result.stats[0].success_rate == 1.0 and np.isnan(r.log_prob[r.policy == 0]).all()
    # sac labels in a [-1, 1] Box are SB3's values, no Jacobian
    rows = r.policy == 1
    with torch.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(r.observations[rows]))
        sb3 = model.actor.action_dist.proba_distribution(mean, log_std).log_prob(torch.as_tensor(r.actions[rows])).numpy()
    np.testing.assert_allclose(r.log_prob[rows], sb3, atol=1e-4)
    # each episode replays from the base description + its seed stream (documented rule)
    i = 1
    replay_env.unwrapped.seed(episode_streams(4, "scripted-expert", i)[0])
    obs, _ = replay_env.reset()
    np.testing.assert_allclose(episode_goal(replay_env), r.goal[i], atol=1e-6)
    sl = r.episode_slice(i)
    np.testing.assert_array_equal(obs.astype(np.float32), r.observations[sl][0])
    flags = []
    for a in r.actions[sl]:
        obs, reward, *_, info = replay_env.step(a)
        flags.append(step_success(info))
    np.testing.assert_array_equal(flags, r.success[sl])
    np.testing.assert_array_equal(obs.astype(np.float32), r.final_observation[i])


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--policies", "sac-nope", "--episodes", "1"], "no policy 'sac-nope' in zoo"),
        (["--policies", "0.2", "--episodes", "0"], "episodes must be positive"),
        (["--policies", "0.2", "--episodes", "1", "--kind", "gaussian-noise", "--noise", "-0.1"], "--noise must be positive"),
        (["--policies", "0.2", "--episodes", "1", "--noise", "0.1"], "--noise applies to --kind gaussian-noise"),
        (["--policies", "0.2"], "give exactly one of episodes or steps"),
        (["--policies", "0.2,0.2", "--episodes", "1"], "listed twice"),
        (["--policies", "0.2", "--episodes", "1", "--kind", "greedy"], "--kind must be one of"),
        (["--policies", "0.2", "--episodes", "1", "--num-envs", "0"], "--num-envs must be positive"),
    ],
)
def test_bad_input_one_error_line_exit_2(zoo, tmp_path, args, fragment):
    out = tmp_path / "x.h5"
    result = runner.invoke(app, ["record", "--zoo", str(zoo.folder), "--out", str(out), *args])
    assert result.exit_code == 2, result.output
    lines = error_lines(result)
    assert len(lines) == 1 and fragment in lines[0], result.output
    assert not out.exists() and not journal_dir(out).exists()


def test_unknown_policy_lists_known_ids(zoo, tmp_path):
    result = runner.invoke(app, ["record", "--zoo", str(zoo.folder), "--policies", "bogus", "--episodes", "1",
                                 "--out", str(tmp_path / "x.h5")])
    assert all(i in error_lines(result)[0] for i in zoo.ids())


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--zoo", "no/such/zoo", "--policies", "0.2"], "zoo folder no/such/zoo does not exist"),
        (["--policies", "0.2"], "policy '0.2' needs a zoo"),
        (["--policies", "random"], "needs an environment"),
        (["--policies", "random", "--env", "CartPole-v1"], "has action space Discrete(2)"),
        (["--policies", "random", "--env", "Pendulum-v9"], "unknown environment or task 'Pendulum-v9'"),
    ],
)
def test_bad_zoo_or_env_exit_2(tmp_path, args, fragment):
    result = runner.invoke(app, ["record", "--episodes", "1", "--out", str(tmp_path / "x.h5"), *args])
    assert result.exit_code == 2, result.output
    lines = error_lines(result)
    assert len(lines) == 1 and fragment in lines[0], result.output


def test_random_without_a_zoo_and_help_example(tmp_path):
    out = tmp_path / "rand.h5"
    result = runner.invoke(app, ["record", "--policies", "random", "--env", "Pendulum-v1", "--episodes", "2",
                                 "--max-episode-steps", "10", "--compression", "gzip", "--out", str(out)])
    assert result.exit_code == 0, result.output
    r = read_rollouts(out)
    assert r.policy_ids() == ["random"] and r.n_steps == 20
    help_text = runner.invoke(app, ["record", "--help"], env={"COLUMNS": "200"}).output
    assert "Example: pplkit record --zoo" in " ".join(help_text.split())


def test_python_api_callable_and_mismatched_model(zoo):
    env = make_env(zoo.env)
    const = callable_behaviour(lambda obs: np.full((len(obs), 1), 0.5, np.float32), env.action_space, "half")
    r = record_rollouts(config("half", episodes=2, max_episode_steps=5, num_envs=1), "Pendulum-v1", const).rollouts
    np.testing.assert_array_equal(r.actions, 0.5)
    assert r.policies[0].kind == "deterministic" and np.isnan(r.log_prob).all()
    with pytest.raises(PplkitError, match="acts in"):
        record_rollouts(config("half", episodes=1), "MountainCarContinuous-v0", const)


def test_a_second_recorder_of_the_same_output_is_refused(zoo, tmp_path):
    from pplkit.record.journal import Journal

    out = tmp_path / "busy.h5"
    with Journal.open(out, {"format": 1, "args": {}}, resume=False):
        with pytest.raises(PplkitError, match="another pplkit process is recording"):
            record_rollouts(config(episodes=1), zoo.env, random_behaviour(make_env(zoo.env).action_space), out=out)
