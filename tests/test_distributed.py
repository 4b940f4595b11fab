"""pplkit.executor and pplkit.build.ray_executor: builds whose units run elsewhere write the files of a local build.

The plain build (no executor) is the reference. The same recipes built through units — in
this process (LocalExecutor, cut finely) and on a local Ray instance (2 CPUs) — must give
rollouts, labels and dataset files with the same content checksums; a unit whose worker is
killed is retried by Ray; a unit that keeps failing stops the build and keeps what finished.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.build.builder import BUILD_FILE, build, build_many, content_checksum
from pplkit.build.recipe import load_recipe
from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.executor import Executor, LocalExecutor, Unit, unit_count
from pplkit.label.critic_pass import critic_chunks
from tests.fixtures_recipe import recipe_text, write_recipe
from tests.fixtures_zoo import make_zoo

pytestmark = pytest.mark.slow  # builds through executors and Ray

runner = CliRunner()

TASKS = (("pendulum", "Pendulum-v1", 3), ("mountaincar", "MountainCarContinuous-v0", 5))
# trains its own oracle (no zoo) and labels with it
TRAINED = recipe_text(
    "trained", seed=1, zoo=None,
    oracle={"steps": 300, "net": [32, 32], "batch_size": 64, "learning_starts": 100, "eval_every": 150,
            "eval_episodes": 2, "confirm_episodes": 0, "milestones": [-1500.0], "max_episode_steps": 50,
            "checkpoint_every": 150},
    record={"policies": ["oracle"]},
    label={"scores": ["advantage"], "segments": 10, "policy_labels": None},
    export={"formats": None},
)
FILES = ("rollouts.h5", "labels.h5", "dataset.h5")


@pytest.fixture()
def recipes(tmp_path) -> list[Path]:
    paths = []
    for name, env, seed in TASKS:
        make_zoo(tmp_path / f"zoo-{name}", env, milestones=(0.2, 0.5), seed=seed)
        paths.append(write_recipe(tmp_path / f"{name}.toml", name, env, seed, zoo=f"zoo-{name}",
                                  record={"episodes": 5}, label={"batch_size": 100}))
    return paths


def checksums(folder: Path) -> dict[str, str | None]:
    return {name: content_checksum(folder / name) for name in FILES}


def same_training(a: Path, b: Path) -> None:
    """Two builds that trained their oracle: same weights, recorded steps and scores.

    (Their files differ: a checkpoint zip holds the time it was written, and the rollouts
    keep each checkpoint's sha256 and path.)
    """
    import torch

    from pplkit.oracle.zoo import load_zoo
    from pplkit.oracle.zoo_models import load_oracle
    from pplkit.storage.labels import read_labels
    from pplkit.storage.rollouts import read_rollouts

    zoo_a, zoo_b = load_zoo(a / "zoo"), load_zoo(b / "zoo")
    assert [e.id for e in zoo_a.entries] == [e.id for e in zoo_b.entries] and len(zoo_a.entries) == 2
    for entry in zoo_a.entries:
        ma, mb = load_oracle(a / "zoo", entry.id).model, load_oracle(b / "zoo", entry.id).model
        assert all(torch.equal(x, y) for x, y in zip(ma.policy.state_dict().values(), mb.policy.state_dict().values()))
    ra, rb = read_rollouts(a / "rollouts.h5"), read_rollouts(b / "rollouts.h5")
    for name in ("observations", "actions", "log_prob", "rewards"):
        assert np.array_equal(getattr(ra, name), getattr(rb, name)), name
    assert np.array_equal(read_labels(a / "labels.h5").scores["advantage"], read_labels(b / "labels.h5").scores["advantage"])
    assert sorted(p.relative_to(a).as_posix() for p in (a / "zoo").rglob("*") if p.is_file()) == \
        sorted(p.relative_to(b).as_posix() for p in (b / "zoo").rglob("*") if p.is_file())


def stage_status(folder: Path) -> dict[str, str]:
    return {stage: entry["status"] for stage, entry in json.loads((folder / BUILD_FILE).read_text())["stages"].items()}


class Wrapped(Executor):
    """Another executor with some units' functions replaced (``change(unit) -> unit``); counts units."""

    def __init__(self, inner: Executor, change: Any = None) -> None:
        super().__init__()
        self.inner, self.change = inner, change or (lambda unit: unit)
        self.parallelism, self.in_process = inner.parallelism, inner.in_process
        self.names: list[str] = []

    def share(self, value: Any) -> Any:
        return self.inner.share(value)

    def run(self, units, on_result=None):
        self.names += [u.name for u in units]
        return self.inner.run([self.change(u) for u in units], on_result)


def die_once(marker: str, fn: Any, *args: Any) -> Any:
    """Kill this worker process (SIGKILL) the first time; run ``fn`` the next."""
    if not os.path.exists(marker):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return fn(*args)


def oserror_once(marker: str, fn: Any, *args: Any) -> Any:
    """Raise a transient OSError the first time; run ``fn`` the next."""
    if not os.path.exists(marker):
        Path(marker).touch()
        raise OSError("disk hiccup (injected)")
    return fn(*args)


def always_fail(*args: Any) -> Any:
    raise RuntimeError("injected failure")


def sabotage(pick: str, wrapper: Any, marker: Path) -> Any:
    """A ``change`` that wraps the first unit whose name starts with ``pick``."""
    done = []

    def change(unit: Unit) -> Unit:
        if done or not unit.name.startswith(pick):
            return unit
        done.append(unit.name)
        return dataclasses.replace(unit, fn=wrapper, args=(str(marker), unit.fn, *unit.args))

    return change


# ---------------------------------------------------------------- without Ray


def test_chunks_are_whole_batches_and_unit_counts():
    # 10 rows in batches of 3 → batches [0,3) [3,6) [6,9) [9,10); 2 units → 2 batches each
    assert critic_chunks(10, 3, 2) == [(0, 6), (6, 10)]
    assert critic_chunks(10, 3, 10) == [(0, 3), (3, 6), (6, 9), (9, 10)]
    assert critic_chunks(10, 20, 4) == [(0, 10)]
    assert unit_count(LocalExecutor(1)) == 2 and unit_count(LocalExecutor(3), 2) == 3 and unit_count(LocalExecutor(1), 5) == 1


def test_units_in_this_process_give_the_files_of_a_plain_build(recipes, tmp_path):
    loaded = [load_recipe(p) for p in recipes]
    build_many(loaded, [tmp_path / "plain" / r.name for r in loaded])
    units = Wrapped(LocalExecutor(parallelism=4))
    build_many(loaded, [tmp_path / "units" / r.name for r in loaded], executor=units)
    for r in loaded:
        assert checksums(tmp_path / "units" / r.name) == checksums(tmp_path / "plain" / r.name), r.name
        assert all(checksums(tmp_path / "plain" / r.name).values())
    # the work really was cut: 5 episodes in batches of 2 → chunks of 2, 2, 1 per policy; the
    # critic passes (batches of 100 // 5 = 20 states) into up to 8 units each
    record = [n for n in units.names if n.startswith("record")]
    assert len(record) == 2 * 3 * 2 and "record sac-step1000-sr0.20 episodes 4-4" in record
    assert sum(n.startswith("critic values") for n in units.names) >= 2 * 4
    assert sum(n.startswith("critic KL") for n in units.names) >= 2 * 4


def test_oracle_training_as_a_unit_gives_the_weights_of_a_local_training(tmp_path):
    import torch

    torch.set_num_threads(1)
    (tmp_path / "trained.toml").write_text(TRAINED)
    recipe = load_recipe(tmp_path / "trained.toml")
    build(recipe, tmp_path / "plain", allow_training=True)
    units = Wrapped(LocalExecutor())
    result = build(recipe, tmp_path / "unit", executor=units, allow_training=True)
    assert {r.stage: r.status for r in result.stages}["oracle"] == "ran"
    assert units.names[0] == "trained: oracle training Pendulum-v1 seed 1"
    same_training(tmp_path / "plain", tmp_path / "unit")
    assert build(recipe, tmp_path / "unit", executor=units, allow_training=True).stages[0].status == "skipped"


def test_a_failing_unit_stops_the_build_and_keeps_what_finished(recipes, tmp_path):
    loaded = [load_recipe(p) for p in recipes]
    outs = [tmp_path / "out" / r.name for r in loaded]
    # recipes build one after another here: the critic units after the first recipe's labels fail
    failing = Wrapped(LocalExecutor(parallelism=2), lambda u: dataclasses.replace(u, fn=always_fail)
                      if u.name.startswith("critic") and (outs[0] / "labels.h5").exists() else u)
    with pytest.raises(RuntimeError, match="injected failure"):
        build_many(loaded, outs, executor=failing)
    # the first recipe finished; the second kept its recording, its labelling did not finish
    assert stage_status(outs[0]) == {"record": "done", "label": "done", "export": "done"}
    assert stage_status(outs[1]) == {"record": "done", "label": "failed"}
    assert not (outs[1] / "labels.h5").exists()
    again = build_many(loaded, outs, executor=LocalExecutor(parallelism=2))
    assert [{r.stage: r.status for r in res.stages} for res in again] == [
        {"oracle": "given", "record": "skipped", "label": "skipped", "export": "skipped"},
        {"oracle": "given", "record": "skipped", "label": "ran", "export": "ran"},
    ]


def test_a_failed_recording_keeps_its_finished_chunks(recipes, tmp_path):
    from pplkit.record.journal import journal_dir

    recipe = load_recipe(recipes[0])
    build(recipe, tmp_path / "plain")
    # chunks of 2, 2, 1 episodes per policy; the first chunk of the second policy fails
    bad = "record sac-step2000-sr0.50 episodes 0-1"
    failing = Wrapped(LocalExecutor(parallelism=4), lambda u: dataclasses.replace(u, fn=always_fail) if u.name == bad else u)
    with pytest.raises(RuntimeError, match="injected failure"):
        build(recipe, tmp_path / "out", executor=failing)
    assert stage_status(tmp_path / "out") == {"record": "failed"}
    assert len(list(journal_dir(tmp_path / "out" / "rollouts.h5").glob("*.npz"))) == 5  # the first policy's episodes
    again = Wrapped(LocalExecutor(parallelism=4))
    build(recipe, tmp_path / "out", executor=again)
    assert [n for n in again.names if n.startswith("record")] == [
        f"record sac-step2000-sr0.50 episodes {chunk}" for chunk in ("0-1", "2-3", "4-4")]
    assert checksums(tmp_path / "out") == checksums(tmp_path / "plain")


def test_two_recipes_into_one_folder_are_refused(recipes, tmp_path):
    recipe = load_recipe(recipes[0])
    with pytest.raises(PplkitError, match="would both build into"):
        build_many([recipe, recipe], [tmp_path / "x", tmp_path / "x"])


def test_ray_missing_is_one_error_line(recipes, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    result = runner.invoke(app, ["build", str(recipes[0]), "--out", str(tmp_path / "out"), "--ray", "local"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "install pplkit[ray]" in lines[0], result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address", ["demo", "head-node", "http://head:6379", ""])
def test_a_bad_ray_address_is_one_error_line(recipes, tmp_path, address):
    result = runner.invoke(app, ["build", str(recipes[0]), "--ray", address, "--out", str(tmp_path / "o")])
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert result.exit_code == 2 and len(lines) == 1 and "is not a Ray address" in lines[0], result.output
    assert not (tmp_path / "o").exists()


def test_ray_needs_an_address(recipes, tmp_path):
    result = runner.invoke(app, ["build", str(recipes[0]), "--out", str(tmp_path / "o"), "--ray"])
    assert result.exit_code == 2 and "requires an argument" in result.output, result.output
    assert not (tmp_path / "o").exists()


def test_no_cluster_at_the_address_is_one_error_line(recipes, tmp_path):
    pytest.importorskip("ray")
    import socket

    with socket.socket() as s:  # a port on which nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    result = runner.invoke(app, ["build", str(recipes[0]), "--out", str(tmp_path / "out"), "--ray", f"127.0.0.1:{port}"])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and f"no Ray cluster answers at 127.0.0.1:{port}" in lines[0], result.output
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- on a local Ray instance


@pytest.fixture(scope="module")
def ray_instance():
    from pplkit.build.ray_executor import local_only_environment

    local_only_environment()  # 127.0.0.1 only, no usage statistics
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    # workers cannot import this test module (pytest put its folder on sys.path): send its
    # saboteurs (die_once, …) by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    ray.shutdown()


def test_ray_build_of_two_recipes_matches_the_local_build(ray_instance, recipes, tmp_path):
    loaded = [load_recipe(p) for p in recipes]
    build_many(loaded, [tmp_path / "local" / r.name for r in loaded])
    result = runner.invoke(app, ["build", *map(str, recipes), "--out", str(tmp_path / "ray"), "--ray", "local"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert "ray: local, 2 CPUs" in result.output and "build mountaincar" in result.output
    for r in loaded:
        assert checksums(tmp_path / "ray" / r.name) == checksums(tmp_path / "local" / r.name), r.name
        assert stage_status(tmp_path / "ray" / r.name) == {"record": "done", "label": "done", "export": "done"}
    assert ray_instance.is_initialized()  # the CLI used the running instance and left it running


def test_killed_worker_and_transient_error_are_retried(ray_instance, recipes, tmp_path):
    from pplkit.build.ray_executor import RayExecutor

    recipe = load_recipe(recipes[0])
    build(recipe, tmp_path / "local")
    kill_record = sabotage("record", die_once, tmp_path / "killed-record")
    kill_critic = sabotage("critic values", die_once, tmp_path / "killed-critic")
    flaky_kl = sabotage("critic KL", oserror_once, tmp_path / "oserror-kl")
    executor = Wrapped(RayExecutor(), lambda u: flaky_kl(kill_critic(kill_record(u))))
    result = build(recipe, tmp_path / "ray", executor=executor)
    assert {r.stage: r.status for r in result.stages} == {"oracle": "given", "record": "ran", "label": "ran", "export": "ran"}
    for marker in ("killed-record", "killed-critic", "oserror-kl"):
        assert (tmp_path / marker).exists(), marker  # the first attempt did run, and die
    assert checksums(tmp_path / "ray") == checksums(tmp_path / "local")


def test_ray_trains_the_oracle_of_a_local_training(ray_instance, tmp_path):
    from pplkit.build.ray_executor import RayExecutor

    (tmp_path / "trained.toml").write_text(TRAINED)
    recipe = load_recipe(tmp_path / "trained.toml")
    build(recipe, tmp_path / "plain", allow_training=True)
    build(recipe, tmp_path / "ray", executor=RayExecutor(), allow_training=True)
    same_training(tmp_path / "plain", tmp_path / "ray")


def test_a_unit_failing_on_ray_stops_the_build(ray_instance, recipes, tmp_path):
    from pplkit.build.ray_executor import RayExecutor

    recipe = load_recipe(recipes[0])
    executor = Wrapped(RayExecutor(), lambda u: dataclasses.replace(u, fn=always_fail) if u.name.startswith("critic KL") else u)
    with pytest.raises(PplkitError, match=r"critic KL of steps .* failed on Ray \(RuntimeError: injected failure; not retried\)"):
        build(recipe, tmp_path / "out", executor=executor)
    assert stage_status(tmp_path / "out") == {"record": "done", "label": "failed"}
    again = build(recipe, tmp_path / "out", executor=RayExecutor())
    assert {r.stage: r.status for r in again.stages}["record"] == "skipped"
