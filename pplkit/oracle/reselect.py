"""Choose a finished run's milestones and oracle again, with its held-out check: ``pplkit oracle select``.

A run's checkpoints, and what was measured of them (run.json), stay; only the choice is made
again, under the tolerance and held-out size given (default: the run's own). Measurements
already made are reused, so re-selecting costs only what it measures anew: a run trained
before the held-out check existed gets its check here, and a re-selection with the same
settings measures nothing. zoo.json is rewritten atomically; run.json records the command.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pplkit.envs import make_env
from pplkit.errors import PplkitError
from pplkit.options import option_fields
from pplkit.oracle.config import TrainConfig
from pplkit.oracle.run import TrainingRun, TrainReporter
from pplkit.oracle.run_folder import RUN_FILE, read_run
from pplkit.oracle.train import policy_kwargs
from pplkit.oracle.zoo import Zoo, load_zoo
from pplkit.storage.atomic import output_lock
from pplkit.threads import compute_threads


def reselect_run(
    out: Path | str,
    *,
    milestone_tolerance: float | None = None,
    heldout_episodes: int | None = None,
    reporter: TrainReporter | None = None,
    command: str | None = None,
) -> Zoo:
    """Re-run milestone selection and the held-out check on the finished run in ``out``; returns its new zoo.

    Raises :class:`PplkitError` if ``out`` is not a finished run folder or an override is out of range.
    """
    out = Path(out)
    overrides: dict[str, Any] = {}
    if milestone_tolerance is not None:
        overrides["milestone_tolerance"] = milestone_tolerance
    if heldout_episodes is not None:
        overrides["heldout_episodes"] = heldout_episodes
    fields = {f.name: f for f in option_fields(TrainConfig)}
    for name, value in overrides.items():  # the declared ranges, before any file is read
        why = fields[name].info.problem(value)
        if why is not None:
            raise PplkitError(f"--{name.replace('_', '-')} {why}")
    stored = read_run(out)
    if not stored.get("finished"):
        raise PplkitError(f"the run in {out} has not finished", f"finish it first: pplkit oracle train --resume --out {out}")
    config = TrainConfig.from_dict({**stored["config"], **overrides}, where=str(out / RUN_FILE))
    reporter = reporter or TrainReporter()
    with output_lock(out / "run"), compute_threads(config.threads):
        from stable_baselines3 import SAC

        stored["config"] = config.to_dict()
        stored["commands"] = [*stored.get("commands", [stored.get("command")]), command]
        run = TrainingRun(config, out, reporter, command, stored)
        env = make_env(run.desc)
        try:
            # only the architecture is used: saved checkpoints are loaded into it one by one
            model = SAC("MlpPolicy", env, policy_kwargs=policy_kwargs(config), seed=config.seed, device="cpu",
                        learning_starts=config.learning_starts, buffer_size=1, verbose=0)
            run.select(model, int(stored.get("steps_done", 0)))
            run.write_run()
        finally:
            run.close()
            env.close()
    return load_zoo(out)
