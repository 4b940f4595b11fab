"""Rendering: the backend is chosen or refused clearly, and a restored step renders the frame it rendered live."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pplkit.errors import PplkitError
from pplkit.render import backend


def _live_and_restored(out_path: str) -> None:
    """Child process: record 30 steps rendering each live, then restore them in a fresh env and render again."""
    from pplkit.envs import describe_env, make_env
    from pplkit.record.sim_state import capture, replay_reset, restore_step, sim_state_spec
    from pplkit.render.frames import FrameRenderer, RenderSettings

    desc = describe_env("button-press-v3", seed=0)
    settings = RenderSettings(size=64, camera="corner", backend=os.environ["MUJOCO_GL"])
    env = make_env(desc)
    spec = sim_state_spec(env)
    renderer = FrameRenderer(env, settings)
    rng = np.random.default_rng(0)
    obs = replay_reset(env, 5)
    states, observations, live = [], [], []
    for _ in range(30):
        state = np.empty(spec.size)
        capture(env, spec, state)
        states.append(state)
        observations.append(obs)
        live.append(renderer.render_current())
        obs = env.step(rng.uniform(-1, 1, 4).astype(np.float32))[0]
    fresh = make_env(desc)
    again = FrameRenderer(fresh, settings)
    restored = []
    for t in (29, 0, 17, 3):
        restore_step(fresh, spec, states[t], observations[t], t, reset_seed=5)
        restored.append(again.render_current())
    np.savez(out_path, live=np.stack(live), restored=np.stack(restored))


def test_a_restored_state_renders_the_frame_rendered_live(render_backend, tmp_path):
    env = {**os.environ, **backend.backend_environment(render_backend)}
    out = tmp_path / "frames.npz"
    code = f"from tests.test_render import _live_and_restored; _live_and_restored({json.dumps(str(out))})"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    frames = np.load(out)
    live, restored = frames["live"], frames["restored"]
    assert live.shape == (30, 64, 64, 3) and live.dtype == np.uint8
    assert live.std() > 10 and not np.array_equal(live[0], live[29])  # a scene that moves, not a blank frame
    for frame, t in zip(restored, (29, 0, 17, 3)):
        np.testing.assert_array_equal(frame, live[t], err_msg=f"step {t}")


def test_an_unusable_backend_is_refused_with_its_reason(monkeypatch):
    with pytest.raises(PplkitError, match="unknown render backend 'vulkan'"):
        backend.choose_backend("vulkan")
    monkeypatch.setattr(backend, "probe", lambda name, timeout=60.0: f"{name}: cannot open display")
    with pytest.raises(PplkitError) as info:
        backend.choose_backend()
    assert "egl: cannot open display; osmesa: cannot open display" in str(info.value)
    assert "apt-get install libosmesa6" in info.value.hint
