"""TrainConfig (pplkit/oracle/config.py): checked once, when built; its JSON form is what run.json and zoo.json store."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig
from pplkit.oracle.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_config_keeps_its_old_import_path():
    import pplkit.oracle.train as train

    assert train.TrainConfig is TrainConfig and issubclass(TrainConfig, CheckedConfig)
    for name in ("load_config_file", "train_options", "read_run", "RUN_FILE", "EVALS_FILE", "describe_training",
                 "TrainReporter", "check_train_output", "is_run_folder", "train_oracle"):
        assert hasattr(train, name), name
    assert not hasattr(train, "validate_config")  # folded into TrainConfig.check_rules
    assert not hasattr(train, "_training_env")  # dead code, deleted


def test_a_declared_range_is_checked_when_built():
    with pytest.raises(PplkitError, match="steps"):
        TrainConfig(env="Pendulum-v1", steps=0)
    with pytest.raises(PplkitError, match="oracle-bar"):
        TrainConfig(env="Pendulum-v1", steps=10, oracle_bar=1.5)


def test_a_cross_field_rule_is_checked_when_built_and_when_replaced():
    with pytest.raises(PplkitError, match="demo-bc needs demonstrations"):
        TrainConfig(env="Pendulum-v1", steps=10, demo_bc=0.4)
    ok = TrainConfig(env="Pendulum-v1", steps=10)
    with pytest.raises(PplkitError, match="demo-bc needs demonstrations"):
        dataclasses.replace(ok, demo_bc=0.4)  # a replaced config is a new one: checked again
    with pytest.raises(PplkitError, match="unknown environment|close matches|not a known|Did you mean|no environment"):
        TrainConfig(env="NoSuchEnv-v9", steps=10)
    with pytest.raises(PplkitError, match="demos file .*nothing.h5 does not exist"):
        TrainConfig(env="Pendulum-v1", steps=10, demos="nothing.h5")


def test_milestone_targets_follow_the_env_metric():
    assert TrainConfig(env="Pendulum-v1", steps=10).milestone_targets() == ()
    assert TrainConfig(env="button-press-v3", steps=10).milestone_targets() == (0.2, 0.5, 1.0)
    assert TrainConfig(env="Pendulum-v1", steps=10, milestones=(-5000.0, 0.0)).milestone_targets() == (-5000.0, 0.0)
    with pytest.raises(PplkitError):  # success rates lie in (0, 1]: refused when built, not when training starts
        TrainConfig(env="button-press-v3", steps=10, milestones=(0.5, 2.0))


def test_the_json_form_round_trips_and_keeps_run_json_keys():
    config = TrainConfig(env="Pendulum-v1", steps=300, net=(32, 16), milestones=(-5000.0,), demo_noise=(0.0, 0.3))
    d = config.to_dict()
    assert d["net"] == [32, 16] and d["milestones"] == [-5000.0] and d["demo_noise"] == [0.0, 0.3]
    assert d["env"] == "Pendulum-v1" and d["steps"] == 300 and d["lr"] == 3e-4 and d["buffer_size"] is None
    assert set(d) == {f.name for f in dataclasses.fields(TrainConfig)}
    assert TrainConfig.from_dict(json.loads(json.dumps(d))) == config


@pytest.mark.parametrize("zoo", sorted((ROOT / "datasets" / "oracles").glob("*/zoo.json")), ids=lambda p: p.parent.name)
def test_every_shipped_zoo_config_builds_again(zoo):
    """What --resume and oracle select rebuild from a stored config: the shipped zoos' configs still make a TrainConfig."""
    stored = json.loads(zoo.read_text())["config"]
    config = TrainConfig.from_dict(stored, where=str(zoo))
    d = config.to_dict()
    assert {k: d[k] for k in stored} == stored  # keys added since (e.g. heldout_episodes) take their defaults


def test_the_refit_and_eval_configs_are_checked_when_built():
    from pplkit.oracle.evaluate import EvalConfig
    from pplkit.oracle.refit import RefitConfig

    assert issubclass(RefitConfig, CheckedConfig) and issubclass(EvalConfig, CheckedConfig)
    with pytest.raises(PplkitError, match="steps"):
        RefitConfig(steps=0)
    with pytest.raises(PplkitError, match="online-steps needs an online share above 0"):
        RefitConfig(steps=10, online_share=0.0, online_steps=5)
    assert RefitConfig(steps=10, online_share=0.0).effective_online_steps() == 0
    with pytest.raises(PplkitError, match="episodes"):
        EvalConfig(episodes=0)
    with pytest.raises(PplkitError, match="--episodes 1000000000000"):  # ranges pass; the memory rule refuses it
        EvalConfig(episodes=10**12)
    assert not hasattr(RefitConfig, "check") and not hasattr(EvalConfig, "check")
