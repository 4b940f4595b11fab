"""``pplkit oracle refit``: the critic refit lowers the TD error, leaves actor and α alone, and writes a zoo that labels.

A tiny Pendulum zoo (:func:`tests.fixtures_zoo.make_zoo`, 32×32 SACs), 4 recorded episodes
(800 steps) and 300 gradient steps: a few seconds for the whole module.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import h5py
import pytest
import torch
from typer.testing import CliRunner

from pplkit.build.builder import REFIT_DIR, build
from pplkit.build.recipe import load_recipe
from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.options import option_fields
from pplkit.oracle.refit import RefitConfig, refit_zoo
from pplkit.oracle.zoo import ZOO_FILE, load_zoo
from pplkit.oracle.zoo_models import load_oracle
from pplkit.storage.checksums import file_sha256
from pplkit.storage.h5 import open_h5, read_attr
from pplkit.storage.labels import read_labels
from tests.fixtures_recipe import recipe_text
from tests.fixtures_zoo import make_zoo, run_cli
from tests.test_oracle_cli import assert_user_error

runner = CliRunner()
SMALL = RefitConfig(steps=300, online_steps=400, heldout_episodes=2, seed=0)


@dataclasses.dataclass
class Made:
    root: Path
    zoo: Path
    rollouts: Path
    zoo2: Path
    record: dict


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Made:
    root = tmp_path_factory.mktemp("refit")
    make_zoo(root / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    run_cli(["record", "--zoo", str(root / "zoo"), "--policy", "0.2,0.5", "--episodes", "2", "--out", str(root / "rollouts.h5")])
    # --out inside the rollouts file's folder is fine
    result = refit_zoo(root / "zoo", [root / "rollouts.h5"], root / "zoo2", SMALL)
    return Made(root, root / "zoo", root / "rollouts.h5", root / "zoo2", result.record)




def critic_state(model) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.policy.state_dict().items() if k.startswith("critic")}


def test_refit_lowers_the_td_error_on_the_rollouts_and_on_held_out_oracle_episodes(made):
    td = made.record["td_error"]
    assert td["rollouts"]["transitions"] == 800
    assert td["rollouts"]["after"] < 0.5 * td["rollouts"]["before"], td["rollouts"]
    assert td["heldout_oracle"]["after"] < td["heldout_oracle"]["before"], td["heldout_oracle"]
    assert len(td["rollouts"]["before_per_critic"]) == 2  # per twin, then their mean
    assert td["rollouts"]["before"] == pytest.approx(sum(td["rollouts"]["before_per_critic"]) / 2)


def test_actor_and_alpha_are_bit_identical_and_only_the_critics_change(made):
    old, new = load_oracle(made.zoo), load_oracle(made.zoo2)
    before, after = old.model.policy.state_dict(), new.model.policy.state_dict()
    assert before.keys() == after.keys()
    for key in before:
        if key.startswith("actor."):
            assert torch.equal(before[key], after[key]), key
    assert not all(torch.equal(before[k], after[k]) for k in before if k.startswith("critic."))
    assert not all(torch.equal(before[k], after[k]) for k in before if k.startswith("critic_target."))
    assert torch.equal(old.model.log_ent_coef, new.model.log_ent_coef) and old.alpha == new.alpha
    assert new.id == old.id and new.refit is not None and old.refit is None


def test_same_seed_gives_the_same_weights_and_checkpoint(made, tmp_path):
    again = refit_zoo(made.zoo, [made.rollouts], tmp_path / "again", SMALL)
    assert again.record["checkpoint_sha256"] == made.record["checkpoint_sha256"]  # the same bytes
    a, b = load_oracle(made.zoo2).model, load_oracle(tmp_path / "again").model
    assert all(torch.equal(v, critic_state(b)[k]) for k, v in critic_state(a).items())
    other = refit_zoo(made.zoo, [made.rollouts], tmp_path / "other", dataclasses.replace(SMALL, seed=1))
    assert other.record["checkpoint_sha256"] != made.record["checkpoint_sha256"]


def test_the_new_zoo_is_self_contained_and_its_refit_record_names_parent_and_rollouts(made):
    parent, zoo2 = load_zoo(made.zoo), load_zoo(made.zoo2)
    for old, new in zip(parent.entries, zoo2.entries):
        assert new.id == old.id and new.role == old.role
        path = zoo2.checkpoint_path(new)  # inside ZOO2, sha256 checked
        assert path.is_relative_to(made.zoo2.resolve())
        if new.role != "oracle":
            assert new.sha256 == old.sha256 and new.path == old.path
    assert zoo2.oracle.path.endswith("-refit.zip") and zoo2.oracle.sha256 == made.record["checkpoint_sha256"]
    refit = json.loads((made.zoo2 / ZOO_FILE).read_text())["refit"]
    assert refit["parent"]["zoo_sha256"] == file_sha256(made.zoo / ZOO_FILE)
    assert refit["parent"]["oracle_sha256"] == parent.oracle.sha256
    with open_h5(made.rollouts) as f:
        assert [r["content_sha256"] for r in refit["rollouts"]] == [read_attr(f, "content_sha256")]
    assert (refit["steps"], refit["batch_size"], refit["online_share"], refit["seed"]) == (300, 256, 0.5, 0)
    assert refit["online"]["env_seeds"][0] == 40_000 and refit["heldout"]["env_seeds"][0] == 50_000  # disjoint seeds
    assert refit["sac"]["frozen"] == ["actor", "log_ent_coef"] and refit["sac"]["lr"] == 3e-4
    assert sorted(p.name for p in made.root.iterdir() if p.name.startswith(".")) == []  # no temp folder left


def test_label_with_the_refit_zoo_records_the_refit_in_provenance(made, tmp_path):
    label = ["--score", "advantage", "--segments", "4", "--segment-length", "8", "--value-samples", "4"]
    run_cli(["label", str(made.rollouts), "--oracle", str(made.zoo2), *label, "--out", str(tmp_path / "l2.h5")])
    oracle = read_labels(tmp_path / "l2.h5").provenance["oracle"]
    assert oracle["sha256"] == made.record["checkpoint_sha256"]
    refit = oracle["refit"]
    assert refit["parent_zoo_sha256"] == made.record["parent"]["zoo_sha256"] and refit["steps"] == 300
    assert refit["td_error"]["rollouts"]["after"] == made.record["td_error"]["rollouts"]["after"]
    run_cli(["label", str(made.rollouts), "--oracle", str(made.zoo), *label, "--out", str(tmp_path / "l1.h5")])
    assert "refit" not in read_labels(tmp_path / "l1.h5").provenance["oracle"]


def test_cli_refit_of_two_rollouts_files_prints_the_td_table_at_80_columns(made, tmp_path):
    second = tmp_path / "more.h5"
    run_cli(["record", "--zoo", str(made.zoo), "--policy", "oracle", "--episodes", "1", "--seed", "1", "--out", str(second)])
    out = tmp_path / "zoo2"
    result = runner.invoke(app, ["oracle", "refit", str(made.zoo), str(made.rollouts), str(second), "--steps", "50",
                                 "--online-share", "0", "--heldout-episodes", "1", "--out", str(out)], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "held-out oracle" in result.output and "rollouts (trained on)" in result.output
    assert "oracle (refit)" in result.output
    refit = load_zoo(out).meta["refit"]
    assert len(refit["rollouts"]) == 2 and refit["online"] is None and refit["td_error"]["rollouts"]["transitions"] == 1000
    assert "pplkit oracle refit" in refit["command"] and "--online-share 0.0" in refit["command"]
    help_ = runner.invoke(app, ["oracle", "refit", "--help"], env={"COLUMNS": "200"})
    assert help_.exit_code == 0 and "Example: pplkit oracle refit" in help_.output


@pytest.fixture(scope="module")
def other_task(made) -> Path:
    path = made.root / "mountaincar.h5"
    run_cli(["record", "--env", "MountainCarContinuous-v0", "--policy", "random", "--episodes", "1",
             "--max-episode-steps", "20", "--out", str(path)])
    return path


@pytest.fixture(scope="module")
def no_final_observation(made) -> Path:
    path = made.root / "bad" / "no-final.h5"
    path.parent.mkdir()
    shutil.copyfile(made.rollouts, path)
    with h5py.File(path, "a") as f:
        del f["episodes/final_observation"]
    return path


@pytest.mark.parametrize("case, args, fragment", [
    ("steps 0", ["{zoo}", "{rollouts}", "--steps", "0", "--out", "{tmp}/z"], "steps must be"),
    ("absurd steps", ["{zoo}", "{rollouts}", "--steps", "5000000", "--out", "{tmp}/z"], "got 5000000"),
    ("no steps", ["{zoo}", "{rollouts}", "--out", "{tmp}/z"], "no --steps given"),
    ("share without", ["{zoo}", "{rollouts}", "--steps", "5", "--online-share", "0", "--online-steps", "9", "--out", "{tmp}/z"],
     "online-steps needs"),
    ("other task", ["{zoo}", "{other}", "--steps", "5", "--out", "{tmp}/z"], "are of MountainCarContinuous-v0"),
    ("no final observation", ["{zoo}", "{nofinal}", "--steps", "5", "--out", "{tmp}/z"], "final_observation"),
    ("out is the zoo", ["{zoo}", "{rollouts}", "--steps", "5", "--out", "{zoo}"], "would overwrite the zoo"),
    ("out inside the zoo", ["{zoo}", "{rollouts}", "--steps", "5", "--out", "{zoo}/inner"], "lies inside the zoo"),
    ("out is a rollouts file", ["{zoo}", "{rollouts}", "--steps", "5", "--out", "{rollouts}"], "would overwrite the rollouts file"),
    ("out holds files", ["{zoo}", "{rollouts}", "--steps", "5", "--out", "{tmp}/full"], "already holds files"),
    ("not a zoo", ["{tmp}", "{rollouts}", "--steps", "5", "--out", "{tmp}/z"], "is not a policy zoo"),
    ("missing rollouts", ["{zoo}", "{tmp}/none.h5", "--steps", "5", "--out", "{tmp}/z"], "does not exist"),
])
def test_bad_input_is_one_error_line_and_leaves_no_output(made, other_task, no_final_observation, tmp_path, case, args,
                                                          fragment):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("mine")
    zoo_sum, rollouts_sum = file_sha256(made.zoo / ZOO_FILE), file_sha256(made.rollouts)
    argv = [a.format(zoo=made.zoo, rollouts=made.rollouts, other=other_task, nofinal=no_final_observation, tmp=tmp_path)
            for a in args]
    result = runner.invoke(app, ["oracle", "refit", *argv])
    assert_user_error(result, fragment)
    assert not (tmp_path / "z").exists() and not (made.zoo / "inner").exists()
    assert (tmp_path / "full" / "mine.txt").read_text() == "mine" and len(list((tmp_path / "full").iterdir())) == 1
    assert file_sha256(made.zoo / ZOO_FILE) == zoo_sum and file_sha256(made.rollouts) == rollouts_sum
    assert sorted(made.zoo.iterdir()) == sorted(p for p in made.zoo.iterdir() if not p.name.startswith("."))


def test_force_replaces_an_earlier_refit_zoo_and_nothing_else(made, tmp_path):
    out = tmp_path / "z"
    shutil.copytree(made.zoo2, out)
    quick = dataclasses.replace(SMALL, steps=20, seed=3)
    with pytest.raises(PplkitError, match="already holds an earlier refit zoo"):
        refit_zoo(made.zoo, [made.rollouts], out, quick)
    result = refit_zoo(made.zoo, [made.rollouts], out, quick, replace=True)
    assert load_zoo(out).meta["refit"]["seed"] == 3 and result.record["steps"] == 20
    with pytest.raises(PplkitError, match="already holds files"):
        refit_zoo(made.zoo, [made.rollouts], made.root / "bad", quick, replace=True)


def test_a_failure_while_writing_leaves_neither_the_folder_nor_a_temp(made, tmp_path, monkeypatch):
    import pplkit.oracle.refit as refit

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(refit, "write_refit_checkpoint", broken)
    with pytest.raises(PplkitError, match="could not write"):
        refit_zoo(made.zoo, [made.rollouts], tmp_path / "z", dataclasses.replace(SMALL, steps=5))
    assert list(tmp_path.iterdir()) == []


def test_cli_flags_and_recipe_section_come_from_one_declaration(tmp_path):
    from tests.test_cli_help import command_tree

    flags = command_tree()["oracle refit"]
    for field in option_fields(RefitConfig):
        assert field.info.flags(field.name) in flags, field.name
    make_zoo(tmp_path / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    for refit, fragment in (({"steps": 0}, "steps must be in [1, 1000000], got 0 ([refit] of"),
                            ({"steps": 10, "seed": 1}, "sets seed"),
                            ({"stpes": 10}, "did you mean 'steps'"),
                            ({"online_share": 0.3}, "sets no steps"),
                            ({"steps": 10, "online_share": 1.0}, "online_share must be in [0, 1)")):
        text = recipe_text("r", zoo="zoo") + "\n[refit]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in refit.items())
        (tmp_path / "r.toml").write_text(text)
        with pytest.raises(PplkitError, match=re.escape(fragment)):
            load_recipe(tmp_path / "r.toml")
    result = runner.invoke(app, ["oracle", "refit", str(tmp_path / "zoo"), "x.h5", "--steps", "0", "--out", str(tmp_path / "o")])
    assert_user_error(result, "--steps must be in [1, 1000000], got 0")


@pytest.mark.slow
def test_build_with_a_refit_section_labels_with_the_refit_oracle(tmp_path):
    make_zoo(tmp_path / "zoo", "Pendulum-v1", milestones=(0.2, 0.5))
    text = recipe_text("cpl", zoo="zoo", export={"formats": ["hdf5"]})
    (tmp_path / "r.toml").write_text(text + "\n[refit]\nsteps = 40\nonline_steps = 60\nheldout_episodes = 1\n")
    out = tmp_path / "out"
    first = build(load_recipe(tmp_path / "r.toml"), out)
    assert {r.stage: r.status for r in first.stages} == {"oracle": "given", "record": "ran", "refit": "ran", "label": "ran",
                                                         "export": "ran"}
    zoo2 = load_zoo(out / REFIT_DIR)
    assert zoo2.meta["refit"]["seed"] == 3 and zoo2.meta["refit"]["parent"]["zoo_sha256"] == file_sha256(tmp_path / "zoo" / ZOO_FILE)
    provenance = read_labels(out / "labels.h5").provenance
    assert provenance["oracle"]["sha256"] == zoo2.oracle.sha256 and provenance["oracle"]["refit"]["steps"] == 40
    again = build(load_recipe(tmp_path / "r.toml"), out)
    assert {r.stage: r.status for r in again.stages}["refit"] == "skipped"
    (tmp_path / "r.toml").write_text(text + "\n[refit]\nsteps = 30\nonline_steps = 60\nheldout_episodes = 1\n")
    changed = build(load_recipe(tmp_path / "r.toml"), out)  # the build's own refit zoo is replaced
    statuses = {r.stage: r.status for r in changed.stages}
    assert statuses["record"] == "skipped" and statuses["refit"] == "ran" and statuses["label"] == "ran"
    assert load_zoo(out / REFIT_DIR).meta["refit"]["steps"] == 30
