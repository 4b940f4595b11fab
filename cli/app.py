"""The ``pplkit`` Typer app: global options and the command groups of each stage.

Each stage's commands live in their own module (``cli/inspect.py`` for ``info`` and
``validate`` …) and only parse arguments, call :mod:`pplkit`, and print. The root group
imports a command's module only when that command runs or shows its own ``--help``
(:mod:`pplkit.cli.lazy`), so ``pplkit --help`` starts without numpy, torch or gymnasium.
"""

from __future__ import annotations

import typer

from pplkit._version import __version__
from pplkit.cli.help import HELP_OPTION_NAMES
from pplkit.cli.lazy import LazyCommand, LazyGroup

# In pipeline order, as `pplkit --help` lists them: name, the module whose register(app) adds it, the
# first line of its help (tests/test_cli_start.py checks each line against the command's own help).
COMMANDS = (
    LazyCommand("oracle", "pplkit.cli.oracle", "Train a SAC oracle and its policy zoo; evaluate, pack and refit zoos."),
    LazyCommand("record", "pplkit.cli.record",
                "Record rollouts of behaviour policies, every step tagged with policy id and exact log-prob."),
    LazyCommand("label", "pplkit.cli.label",
                "Sample segments and pairs from rollouts and label them with regret scores of an oracle."),
    LazyCommand("plot", "pplkit.cli.label",
                "Draw per-policy score histograms (one panel per policy) and the score-model agreement; or, with "
                "--pair, contact sheets."),
    LazyCommand("audit", "pplkit.cli.audit",
                "Measure how often labels agree with Monte-Carlo ground truth from restored simulator states."),
    LazyCommand("render", "pplkit.cli.render",
                "Render recorded steps to uint8 images: every step and final observation, or the labelled segments' "
                "steps."),
    LazyCommand("import-labels", "pplkit.cli.import_labels",
                "Import people's labels from Preference Transformer, Uni-RLHF or a CSV into a human-labels file."),
    LazyCommand("agree", "pplkit.cli.agree",
                "How well each score model (partial return, advantage, regret) agrees with people's answers."),
    LazyCommand("annotate", "pplkit.cli.annotate",
                "Ask a person which of two clips is better, in the browser, and write their answers as a labels file."),
    LazyCommand("aggregate", "pplkit.cli.annotate",
                "Merge several annotators' answers into one human-labels file: one pair row per pair, labelled by a "
                "vote."),
    LazyCommand("export", "pplkit.cli.export",
                "Export labels (with the rollouts they were made from) for other code: one self-contained HDF5 "
                "dataset, a Minari dataset, CPL's npz, or Preference-Transformer arrays."),
    LazyCommand("build", "pplkit.cli.build",
                "Run oracle → record → (refit) → label → (images) → export from TOML recipes; re-runs skip what is "
                "up to date."),
    LazyCommand("info", "pplkit.cli.inspect",
                "Summarize a pplkit file (or a zoo folder): what it is, sizes, episodes per policy, label balance."),
    LazyCommand("validate", "pplkit.cli.inspect",
                "Check files against schema v1: shapes, dtypes, offsets, references and checksums."),
)


class PplkitApp(LazyGroup):
    """The root group: :data:`COMMANDS`, each imported when it runs (``pplkit --help`` imports none of them)."""

    table = COMMANDS


app = typer.Typer(
    cls=PplkitApp,
    name="pplkit",
    help=(
        "Offline preference datasets with regret labels and policy labels (CPL / PPL).\n\n"
        "Pipeline: oracle train → record → label → (audit, oracle refit) → (render) → export → pplkit.load.\n\n"
        "Example: pplkit info rollouts.h5"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": HELP_OPTION_NAMES},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pplkit {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks instead of one-line errors."),
) -> None:
    """Offline preference datasets with regret labels and policy labels (CPL / PPL)."""


def main() -> None:
    """Console-script entry point (``pplkit``): the command, then an exit that a late Ctrl-C cannot turn into a kill."""
    from pplkit.cli.interrupt import finish, is_program

    if not is_program():  # called from Python code: a plain exit
        app()
        return
    try:
        app()
        code: object = 0
    except SystemExit as exc:
        code = exc.code
    finish(code)


if __name__ == "__main__":  # pragma: no cover
    main()
