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


def _in_child(function: str, render_backend: str, out) -> np.lib.npyio.NpzFile:
    """Run ``tests.test_render.<function>(out)`` in a fresh process on the backend (MuJoCo picks it at import)."""
    env = {**os.environ, **backend.backend_environment(render_backend)}
    code = f"from tests.test_render import {function}; {function}({json.dumps(str(out))})"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return np.load(out)


@pytest.mark.slow  # child processes
def test_a_restored_state_renders_the_frame_rendered_live(render_backend, tmp_path):
    frames = _in_child("_live_and_restored", render_backend, tmp_path / "frames.npz")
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


def _views(out_path: str) -> None:
    """Child process: one drawer-open-v3 state drawn from corner2, the cpl preset, and with the goal hidden."""
    from pplkit.envs import describe_env, make_env
    from pplkit.render.frames import CAMERA_PRESETS, FrameRenderer, RenderSettings

    desc = describe_env("drawer-open-v3", seed=0)
    gl = os.environ["MUJOCO_GL"]
    frames, attrs = {}, {}
    for name, settings in {"corner2": RenderSettings(size=64, camera="corner2", backend=gl),
                           "cpl": RenderSettings(size=64, camera="cpl", backend=gl),
                           "cpl_hidden": RenderSettings(size=64, camera="cpl", backend=gl, hide_goal=True)}.items():
        env = make_env(desc)
        obs, _ = env.reset()
        model = env.unwrapped.model
        cam = model.camera("corner2").id
        frames[name] = FrameRenderer(env, settings).render_current()
        # only what is drawn changed: the physics gives the same next observation
        nxt = env.step(np.zeros(4, np.float32))[0]
        attrs[name] = {"fovy": float(model.cam_fovy[cam]), "pos": model.cam_pos[cam].tolist(),
                       "goal_alpha": float(model.site_rgba[model.site("goal").id, 3]), "obs": obs.tolist(),
                       "next": nxt.tolist(), "preset": settings.camera in CAMERA_PRESETS}
    np.savez(out_path, **frames, attrs=json.dumps(attrs))


@pytest.mark.slow  # child processes
def test_the_cpl_view_zooms_corner2_and_hiding_the_goal_changes_only_the_picture(render_backend, tmp_path):
    data = _in_child("_views", render_backend, tmp_path / "views.npz")
    attrs = json.loads(str(data["attrs"]))
    # corner2 as the model has it; the preset moves and zooms it as CPL's image envs do
    assert attrs["corner2"]["fovy"] == 60.0 and attrs["corner2"]["pos"] == pytest.approx([1.3, -0.2, 1.1])
    assert attrs["cpl"]["fovy"] == 20.0 and attrs["cpl"]["pos"] == pytest.approx([1.5, -0.35, 1.1])
    assert attrs["cpl"]["goal_alpha"] == 1.0 and attrs["cpl_hidden"]["goal_alpha"] == 0.0
    assert not np.array_equal(data["corner2"], data["cpl"])
    # stored bottom row first, as CPL's mujoco_py images: the table (brown, top of corner2's view) is at the bottom
    for name in ("corner2", "cpl"):
        assert data[name].dtype == np.uint8 and data[name].shape == (64, 64, 3) and data[name].flags.c_contiguous
    light = {name: data[name].mean(axis=-1) for name in ("corner2", "cpl")}  # the floor is light, the table dark
    assert light["cpl"][:16].mean() > light["cpl"][-16:].mean() + 40  # CPL's: floor at the top, table at the bottom
    changed = np.any(data["cpl"] != data["cpl_hidden"], axis=-1)  # the goal marker: a few pixels, not the scene
    assert 0 < changed.sum() < 0.05 * changed.size
    for name in ("cpl", "cpl_hidden"):
        assert attrs[name]["obs"] == attrs["corner2"]["obs"] and attrs[name]["next"] == attrs["corner2"]["next"]


def test_render_settings_record_the_preset_in_provenance():
    from pplkit.render.frames import RenderSettings

    attrs = RenderSettings(size=64, camera="cpl", hide_goal=True).to_attrs()
    assert attrs["hide_goal"] is True
    assert attrs["camera_preset"] == {"camera": "corner2", "fovy": 20.0, "pos": (1.5, -0.35, 1.1), "flip_rows": True}
    assert "camera_preset" not in RenderSettings(camera="corner").to_attrs()
