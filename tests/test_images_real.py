"""Real frames end to end: a tiny Meta-World recording, rendered from its stored states, exported and loaded.

The frames are made the way ``pplkit render`` makes them (``restore_step`` + ``FrameRenderer``,
in a child process that selects the backend); the test checks that the loader's ``image_a``
of a pair is the render of that segment's restored states, and draws its contact sheet.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

import pplkit
from pplkit.cli.app import app
from pplkit.render import backend

runner = CliRunner()
pytestmark = pytest.mark.slow



def _render_all(rollouts_path: str, images_path: str) -> None:
    """Child process: restore every recorded step, render it and its episode's final observation, write an images file."""
    from pplkit.envs import make_env
    from pplkit.record.sim_state import SimStateSpec, restore_step
    from pplkit.render.frames import FrameRenderer, RenderSettings
    from pplkit.storage.images import Frames, write_images
    from pplkit.storage.rollouts import read_rollouts

    r = read_rollouts(rollouts_path)
    spec = SimStateSpec.from_attrs(r.sim_state_spec)
    env = make_env(r.env)
    settings = RenderSettings(size=32, camera="corner", backend=os.environ["MUJOCO_GL"])
    renderer = FrameRenderer(env, settings)
    image = np.empty((r.n_steps, 32, 32, 3), np.uint8)
    final = np.empty((r.n_episodes, 32, 32, 3), np.uint8)
    for e in range(r.n_episodes):
        sl = r.episode_slice(e)
        for i, t in enumerate(range(sl.start, sl.stop)):
            restore_step(env, spec, r.sim_state[t], r.observations[t], int(r.timestep[t]),
                         reset_seed=int(r.episode_seed[e]) if i == 0 else None)
            image[t] = renderer.render_current()
        env.step(r.actions[sl.stop - 1])  # the final observation s_T: one step on from the last recorded state
        final[e] = renderer.render_current()
    sha = str(r.attrs["content_sha256"])  # what the labels' provenance records
    write_images(images_path, Frames(image, np.arange(r.n_steps), settings.to_attrs(),
                                     {"path": rollouts_path, "content_sha256": sha, "n_steps": r.n_steps,
                                      "n_episodes": r.n_episodes}, final))


def test_real_frames_reach_the_loader_and_the_contact_sheet(render_backend, tmp_path):
    rollouts, labels, images = tmp_path / "r.h5", tmp_path / "l.h5", tmp_path / "images.h5"
    result = runner.invoke(app, ["record", "--policies", "random", "--task", "button-press-v3", "--episodes", "2",
                                 "--max-episode-steps", "24", "--num-envs", "2", "--out", str(rollouts)])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["label", str(rollouts), "--score", "reward", "--segments", "6", "--segment-length", "8",
                                 "--out", str(labels)])
    assert result.exit_code == 0, result.output
    env = {**os.environ, **backend.backend_environment(render_backend)}
    code = (f"from tests.test_images_real import _render_all; "
            f"_render_all({json.dumps(str(rollouts))}, {json.dumps(str(images))})")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    out = tmp_path / "dataset.h5"
    result = runner.invoke(app, ["export", "hdf5", str(labels), "--out", str(out), "--images", str(images)])
    assert result.exit_code == 0, result.output
    import h5py

    with h5py.File(images, "r") as f:
        rendered = f["frames/image"][()]
    ds = pplkit.load(out, lazy=True)
    batch = ds.get_batch(np.arange(len(ds)))
    lb_start = ds._arrays["segments/step_index"]
    rows = lb_start[batch["segment_a"]][:, None] + np.arange(ds.segment_length)
    np.testing.assert_array_equal(batch["image_a"], rendered[rows])
    assert batch["image_a"].std() > 5  # a scene, not a blank frame
    assert ds.render["camera"] == "corner" and ds.render["backend"] == render_backend
    result = runner.invoke(app, ["plot", str(out), "--pair", "0", "--every", "2", "--out", str(tmp_path / "plots")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "plots" / "pair-0.png").stat().st_size > 1000
