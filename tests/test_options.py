"""pplkit.options: one schema per stage; the CLI and recipes convert and refuse values the same way."""

from __future__ import annotations

import dataclasses

import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.cli.options import command_line
from pplkit.errors import PplkitError
from pplkit.options import check_options, option, option_fields, options_from_mapping
from pplkit.oracle.train import TrainConfig
from tests.test_cli_help import command_tree

runner = CliRunner()


@dataclasses.dataclass(frozen=True)
class Toy:
    name: str = option(help="A name.", aliases=("title",))
    count: int = option(3, help="How many.", positive=True, hint="pass 1 or more")
    share: float = option(0.5, help="A fraction.", low=0, high=1, high_open=True)
    sizes: tuple[int, ...] = option((8, 8), help="Sizes.", positive=True)
    mode: str = option("a", help="Mode.", choices=("a", "b"))
    cap: int | None = option(None, help="Optional cap.", low=0)
    fast: bool = option(False, help="Go fast.", off_flag="--slow")


def test_values_are_converted_by_the_field_type():
    got = options_from_mapping(Toy, {"title": "x", "count": 7, "share": 0, "sizes": "4, 5", "cap": 2, "fast": True})
    assert got == {"name": "x", "count": 7, "share": 0.0, "sizes": (4, 5), "cap": 2, "fast": True}
    assert options_from_mapping(Toy, {"sizes": [1, 2, 3], "cap": None}) == {"sizes": (1, 2, 3)}
    assert Toy(**options_from_mapping(Toy, {"name": "y"})) == Toy(name="y")


@pytest.mark.parametrize("data, message", [
    ({"count": 0}, "count must be positive, got 0 (here) — pass 1 or more"),
    ({"count": 2.5}, "count = 2.5 is not an integer (here)"),
    ({"count": 2.0}, "count = 2.0 is not an integer (here)"),  # floats are not accepted where integers belong
    ({"count": 1e12}, "count = 1000000000000.0 is not an integer (here)"),  # TOML's episodes = 1e12
    ({"sizes": "4,5.0"}, "sizes = '4,5.0' is not a list of integers (here)"),
    ({"count": 2**63}, "count must fit a 64-bit integer, got 9223372036854775808 (here)"),
    ({"cap": -(2**63) - 1}, "cap must fit a 64-bit integer, got -9223372036854775809 (here)"),
    ({"count": True}, "count = True is not an integer (here)"),
    ({"count": "7"}, "count = '7' is not an integer (here)"),  # a file types its values; only lists come as text
    ({"sizes": "4,x"}, "sizes = '4,x' is not a list of integers (here)"),
    ({"share": 1.0}, "share must be in [0, 1), got 1 (here)"),
    ({"share": float("nan")}, "share must be a finite number, got nan (here)"),
    ({"sizes": "4,0"}, "sizes must be positive, got 0 (here)"),
    ({"sizes": []}, "sizes = [] is not a list of integers (it is empty) (here)"),
    ({"mode": "c"}, "mode must be one of a, b, got 'c' (here)"),
    ({"cap": -1}, "cap must be ≥ 0, got -1 (here)"),
    ({"fast": "yes"}, "fast = 'yes' is not true or false (here)"),
    ({"name": 3}, "name = 3 is not a string (here)"),
    ({"cuont": 3}, "unknown key 'cuont' in here — did you mean 'count'?"),
])
def test_bad_values_are_refused_with_one_message(data, message):
    with pytest.raises(PplkitError) as info:
        options_from_mapping(Toy, data, "here")
    assert str(info.value).startswith(message), str(info.value)


def test_a_config_built_directly_is_checked_the_same_way():
    check_options(Toy(name="x"))
    with pytest.raises(PplkitError, match="count must be positive, got -2"):
        check_options(Toy(name="x", count=-2))
    with pytest.raises(PplkitError, match=r"mode must be one of a, b, got 'z'"):
        check_options(Toy(name="x", mode="z"))


def test_oracle_train_has_one_flag_per_declared_option():
    flags = set(command_tree()["oracle train"])
    declared = [f for f in option_fields(TrainConfig) if f.info.cli]
    assert len(declared) == len(dataclasses.fields(TrainConfig)) - 1  # all but env (--task / --env)
    for field in declared:
        assert field.info.flags(field.name) in flags, field.name
    import typer

    train = typer.main.get_command(app).commands["oracle"].commands["train"]
    off = {o for p in train.params for o in getattr(p, "secondary_opts", [])}
    assert off == {"--no-save-buffer", "--stochastic-eval", "--loop-adam", "--no-early-stop", "--no-expert-labels"}


def test_command_line_and_recipe_refuse_a_value_the_same_way(tmp_path):
    """`--demo-share 1.5` and `demo_share = 1.5` in a recipe's [oracle]: the same words, each naming the option as written."""
    result = runner.invoke(app, ["oracle", "train", "--env", "Pendulum-v1", "--steps", "100", "--demo-share", "1.5",
                                 "--out", str(tmp_path / "run")])
    assert result.exit_code == 2
    cli_error = result.output.strip().splitlines()[0]
    assert cli_error.startswith("error: --demo-share must be in [0, 1), got 1.5 (the command line)")
    recipe = tmp_path / "r.toml"
    recipe.write_text('[recipe]\nname = "r"\nenv = "Pendulum-v1"\n[oracle]\nsteps = 100\ndemo_share = 1.5\n'
                      '[record]\npolicies = ["oracle"]\nepisodes = 1\n[label]\nscores = ["reward"]\nsegments = 4\n'
                      'segment_length = 5\n')
    result = runner.invoke(app, ["build", str(recipe), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    recipe_error = result.output.strip().splitlines()[0]
    assert recipe_error.startswith("error: demo_share must be in [0, 1), got 1.5 ([oracle] of ")
    assert not (tmp_path / "run").exists() and not (tmp_path / "out").exists()
    # a string where an integer belongs is a user error in a recipe too, not an internal one
    recipe.write_text(recipe.read_text().replace("steps = 100", 'steps = "many"').replace("demo_share = 1.5\n", ""))
    result = runner.invoke(app, ["build", str(recipe), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and "steps = 'many' is not an integer" in result.output


def test_the_stored_command_line_is_canonical():
    given = {"steps": 1000, "net": "64,64", "save_buffer": False, "deterministic_eval": True, "lr": 0.001}
    text = command_line(["pplkit", "oracle", "train"], TrainConfig, given, before=["--env", "Pendulum-v1"],
                        after=["--out", "runs/x"])
    assert text == ("pplkit oracle train --env Pendulum-v1 --steps 1000 --net 64,64 --lr 0.001 --no-save-buffer "
                    "--deterministic-eval --out runs/x")


def test_label_has_one_flag_per_label_config_field_and_recipes_use_the_same_schema(tmp_path):
    from pplkit.label.labeller import LabelConfig

    flags = set(command_tree()["label"])
    for field in option_fields(LabelConfig):
        assert field.info.flags(field.name) in flags, field.name
    assert len(option_fields(LabelConfig)) == len(dataclasses.fields(LabelConfig))
    assert "--kl-samples" in flags  # once a recipe-only option
    recipe = tmp_path / "r.toml"
    recipe.write_text('[recipe]\nname = "r"\nenv = "Pendulum-v1"\n[oracle]\nzoo = "z"\n[record]\npolicies = ["random"]\n'
                      'episodes = 1\n[label]\nscores = "reward"\nsegments = 4\nsegment_lenght = 5\n')
    result = runner.invoke(app, ["build", str(recipe), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "unknown key 'segment_lenght' in [label] of" in result.output and "did you mean 'segment-length'" in result.output


def test_record_options_come_from_record_config_on_the_command_line_and_in_recipes(tmp_path):
    from pplkit.record.config import RecordConfig

    flags = set(command_tree()["record"])
    for field in option_fields(RecordConfig):
        assert field.info.flags(field.name) in flags, field.name
    assert {"--policy", "--policies"} <= flags
    cli = runner.invoke(app, ["record", "--env", "Pendulum-v1", "--policy", "random", "--episodes", "0",
                              "--out", str(tmp_path / "r.h5")])
    assert cli.exit_code == 2 and cli.output.startswith("error: --episodes must be positive, got 0 (the command line)")
    body = ('[recipe]\nname = "r"\nenv = "Pendulum-v1"\n[oracle]\nzoo = "z"\n[record]\npolicies = ["oracle"]\n{}'
            '[label]\nscores = "reward"\nsegments = 4\nsegment_length = 5\n')
    _refused_by_build(tmp_path, body, [("episodes = 0\n", "error: episodes must be positive, got 0 ([record] of "),
                                       ("episodes = 1\nseed = 3\n", "error: [record] of "),
                                       ("episodes = 1\nnoise = -1.0\n", "error: noise must be positive, got -1 ([record] of ")])
    assert not (tmp_path / "r.h5").exists()


def _refused_by_build(tmp_path, body: str, cases: list[tuple[str, str]]) -> None:
    """Each ``(text, message)``: the recipe ``body.format(text)`` is refused by ``pplkit build`` with ``message``, nothing written."""
    recipe = tmp_path / "r.toml"
    for text, message in cases:
        recipe.write_text(body.format(text))
        result = runner.invoke(app, ["build", str(recipe), "--out", str(tmp_path / "out")])
        assert result.exit_code == 2 and result.output.startswith(message), result.output
    assert not (tmp_path / "out").exists()


def test_train_options_layer_the_command_line_over_the_config_file_and_resume_keeps_the_run(tmp_path):
    from pplkit.oracle.train import train_options

    path = tmp_path / "oracle.toml"
    path.write_text('task = "Pendulum-v1"\nsteps = 5000\nlr = 0.001\n')
    config, steps = train_options({"steps": 100}, path)
    assert (config.env, config.steps, config.lr, steps) == ("Pendulum-v1", 100, 0.001, 100)
    assert train_options({"steps": 700}, None, resume=True) == (None, 700)
    with pytest.raises(PplkitError, match="--resume uses the run's stored options; got --lr"):
        train_options({"lr": 0.1}, None, resume=True)
    with pytest.raises(PplkitError, match="no step budget given"):
        train_options({"env": "Pendulum-v1"})


def test_render_and_export_options_come_from_their_configs_on_the_command_line_and_in_recipes(tmp_path):
    from pplkit.export.config import ExportConfig
    from pplkit.render.config import RenderConfig

    tree = command_tree()
    for field in option_fields(RenderConfig):
        assert (field.info.flags(field.name) in tree["render"]) == field.info.cli, field.name
    used = {"export hdf5": ("reference_episodes", "reference_seed", "compression"),
            "export minari": ("reference_episodes", "reference_seed", "minari_jpeg"),
            "export cpl": ("cpl_layout", "compression")}  # cpl_compress: recipes; the CLI says --compression gzip
    for command, names in used.items():
        for field in option_fields(ExportConfig):
            assert (field.info.flags(field.name) in tree[command]) == (field.name in names), (command, field.name)
    # the same value refused the same way: on the command line by its flag, in a recipe by its key
    cli = runner.invoke(app, ["export", "hdf5", str(tmp_path / "l.h5"), "--out", str(tmp_path / "d.h5"),
                              "--reference-episodes", "0"])
    assert cli.exit_code == 2 and cli.output.startswith("error: --reference-episodes must be positive, got 0 (the command line)")
    cli = runner.invoke(app, ["render", str(tmp_path / "r.h5"), "--out", str(tmp_path / "i.h5"), "--quality", "best"])
    assert cli.exit_code == 2 and cli.output.startswith("error: --quality must be one of fast, full, got 'best' (the command line)")
    body = ('[recipe]\nname = "r"\nenv = "button-press-v3"\n[oracle]\nzoo = "z"\n[record]\npolicies = ["oracle"]\n'
            'episodes = 1\n[label]\nscores = "reward"\nsegments = 4\nsegment_length = 5\n{}')
    _refused_by_build(tmp_path, body, [
        ("[export]\nreference_episodes = 0\n", "error: reference_episodes must be positive, got 0 ([export] of "),
        ('[images]\nquality = "best"\n', "error: quality must be one of fast, full, got 'best' ([images] of "),
        ("[images]\nprocesses = 0\n", "error: processes must be ≥ 1, got 0 ([images] of ")])
    assert not (tmp_path / "d.h5").exists()
