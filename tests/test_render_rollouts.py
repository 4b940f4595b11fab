"""``pplkit render`` and ``record --render``: frames from stored states, bit for bit, resumable, in parallel.

The rollouts are tiny scripted Meta-World runs (button-press-v3, episodes of 20 steps). A
``record --render`` runs in a fresh process (MuJoCo fixes its OpenGL backend when first
imported, and this test process may have imported it already); ``pplkit render`` renders in
worker processes of its own, so it runs here through the CLI.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.errors import PplkitError
from pplkit.render import backend
from pplkit.render.rollouts import split_units
from pplkit.storage.h5 import open_h5, read_arrays, read_attr
from pplkit.storage.images import read_frames, read_images
from pplkit.storage.views import DiskArray

pytestmark = pytest.mark.slow
runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]



def _pplkit(args: list[str], env_backend: str | None = None, **kwargs) -> subprocess.CompletedProcess:
    """``pplkit ARGS`` in a fresh process (``python -m pplkit.cli.app``)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for key in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        env.pop(key, None)
    if env_backend:
        env.update(backend.backend_environment(env_backend))
    return subprocess.run([sys.executable, "-m", "pplkit.cli.app", *args], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=600, **kwargs)


def _record(out: Path, episodes: int, seed: int = 0, render: int | None = None, env_backend: str | None = None,
            env_id: str = "button-press-v3", policies: str = "scripted") -> Path:
    args = ["record", "--policies", policies, "--env", env_id, "--episodes", str(episodes), "--max-episode-steps", "20",
            "--num-envs", "2", "--seed", str(seed), "--out", str(out)]
    if render is not None:
        args += ["--render", str(render), "--camera", "corner"]
    done = _pplkit(args, env_backend)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def _invoke(args: list[str]):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def files(render_backend, tmp_path_factory):
    """Rollouts recorded with --render 64 (3 episodes × 20 steps), and the same states rendered by pplkit render."""
    folder = tmp_path_factory.mktemp("render")
    rollouts = _record(folder / "rollouts.h5", 3, render=64, env_backend=render_backend)
    result = _invoke(["render", rollouts, "--out", folder / "images.h5", "--size", "64", "--camera", "corner",
                      "--backend", render_backend])
    assert result.exit_code == 0, result.output
    return folder


def test_pplkit_render_reproduces_the_frames_rendered_while_recording_bit_for_bit(files):
    live = read_frames(files / "rollouts.h5", lazy=False, kinds=("rollouts",))
    again = read_images(files / "images.h5", lazy=False)
    T, E = 60, 3
    assert live.image.shape == again.image.shape == (T, 64, 64, 3) and live.image.dtype == again.image.dtype == np.uint8
    assert live.image.std() > 10 and not np.array_equal(live.image[0], live.image[19])  # a scene that moves
    np.testing.assert_array_equal(again.step_index, np.arange(T))
    np.testing.assert_array_equal(live.step_index, again.step_index)
    np.testing.assert_array_equal(again.image, live.image)
    assert again.final_image.shape == (E, 64, 64, 3)
    np.testing.assert_array_equal(again.final_image, live.final_image)
    # each final observation is one step past the episode's last frame: a different view
    assert all(not np.array_equal(again.final_image[e], again.image[20 * e + 19]) for e in range(E))
    for key in ("size", "camera", "fast", "backend", "mujoco_version"):
        assert live.render[key] == again.render[key], key


def test_the_images_file_round_trips_with_its_provenance(files):
    images = read_images(files / "images.h5")
    assert isinstance(images.image, DiskArray)  # lazy: read per indexed frame
    with open_h5(files / "rollouts.h5") as f:
        rollouts_sha = read_attr(f, "content_sha256")
    assert images.rollouts == {"path": str(files / "rollouts.h5"), "content_sha256": rollouts_sha, "n_steps": 60,
                               "n_episodes": 3}
    import mujoco

    assert images.render["mujoco_version"] == mujoco.__version__ and images.render["backend"] in backend.BACKENDS
    assert images.render["size"] == 64 and images.render["camera"] == "corner" and images.render["fast"] is True
    assert images.render["coverage"] == {"mode": "all", "n_frames": 60, "final": True, "labels": None}
    np.testing.assert_array_equal(images.image[[5, 41]], read_images(files / "images.h5", lazy=False).image[[5, 41]])
    result = _invoke(["validate", files / "images.h5"])
    assert result.exit_code == 0, result.output
    import json

    for name, ref in (("images.h5", images.rollouts), ("rollouts.h5", {})):  # pplkit info names the frames
        result = _invoke(["info", files / name, "--json"])
        assert result.exit_code == 0, result.output
        summary = json.loads(result.output)["frames"]
        assert {k: summary[k] for k in ("frames", "height", "width", "every_step", "final_frames", "rollouts")} == {
            "frames": 60, "height": 64, "width": 64, "every_step": True, "final_frames": True, "rollouts": ref}
        assert summary["render"]["mujoco_version"] == mujoco.__version__ and summary["render"]["camera"] == "corner"
    with open_h5(files / "images.h5") as f:  # one frame per chunk, compressed
        assert f["frames/image"].chunks == (1, 64, 64, 3) and f["frames/image"].compression == "gzip"


def test_two_processes_render_the_same_file_as_one(files, render_backend):
    from pplkit.render.config import RenderConfig
    from pplkit.render.rollouts import render_rollouts

    config = RenderConfig(size=64, camera="corner", backend=render_backend)
    one = render_rollouts(config, files / "rollouts.h5", files / "one.h5")
    two = render_rollouts(dataclasses.replace(config, processes=2), files / "rollouts.h5", files / "two.h5")
    assert one.n_units == 3 and one.rendered_frames == two.rendered_frames == 63
    assert one.content_sha256 == two.content_sha256
    with open_h5(files / "images.h5") as f:
        assert read_attr(f, "content_sha256") == one.content_sha256  # and the CLI's file of the same arguments


def test_reading_a_rendered_recording_leaves_frames_on_disk_and_label_export_work(files):
    import tracemalloc

    from pplkit.storage.rollouts import read_rollouts

    frame_bytes = 63 * 64 * 64 * 3  # 774 KB of frames; the steps of 60 rows are a few dozen KB
    arrays, _ = read_arrays(files / "rollouts.h5", kinds=("rollouts",), names=["frames/image"])
    assert arrays["frames/image"].nbytes == 60 * 64 * 64 * 3  # (read_frames asks for them by name)
    for lazy in (False, True):
        tracemalloc.start()
        r = read_rollouts(files / "rollouts.h5", lazy=lazy)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert r.n_steps == 60 and peak < frame_bytes / 2, (lazy, peak)
    labels = files / "labels-live.h5"
    result = _invoke(["label", files / "rollouts.h5", "--score", "reward", "--segments", "6", "--segment-length", "5",
                      "--out", labels])
    assert result.exit_code == 0, result.output
    result = _invoke(["export", "hdf5", labels, "--out", files / "dataset-live.h5"])
    assert result.exit_code == 0, result.output
    assert _invoke(["validate", files / "dataset-live.h5"]).exit_code == 0


def test_labels_mode_renders_exactly_the_covered_steps(files, render_backend):
    from pplkit.storage.labels import read_labels

    labels = files / "labels.h5"
    result = _invoke(["label", files / "rollouts.h5", "--score", "reward", "--segments", "4", "--segment-length", "5",
                      "--seed", "3", "--out", labels])
    assert result.exit_code == 0, result.output
    lb = read_labels(labels)
    covered = sorted({int(s) + j for s, n in zip(lb.segment_step_index, lb.segment_length) for j in range(int(n))})
    result = _invoke(["render", files / "rollouts.h5", "--labels", labels, "--out", files / "covered.h5", "--backend",
                      render_backend, "--processes", "2"])
    assert result.exit_code == 0, result.output
    part = read_images(files / "covered.h5", lazy=False)
    np.testing.assert_array_equal(part.step_index, covered)
    assert part.final_image is None and 0 < len(covered) < 60
    assert part.render["coverage"]["mode"] == "segments" and part.render["coverage"]["labels"]["path"] == str(labels)
    every = read_images(files / "images.h5", lazy=False)
    np.testing.assert_array_equal(part.image, every.image[covered])  # the same pixels as in the full render


def test_labels_of_other_rollouts_are_refused(files, render_backend, tmp_path):
    other = _record(tmp_path / "other.h5", 2, seed=9)
    assert _invoke(["label", other, "--score", "reward", "--segments", "2", "--segment-length", "5", "--out",
                    tmp_path / "other-labels.h5"]).exit_code == 0
    result = _invoke(["render", files / "rollouts.h5", "--labels", tmp_path / "other-labels.h5", "--out",
                      tmp_path / "x.h5", "--backend", render_backend])
    assert result.exit_code == 2
    assert "error: labels" in result.output and "were made from rollouts with content checksum" in result.output
    assert not (tmp_path / "x.h5").exists()


def test_a_killed_render_resumes_to_the_same_file(render_backend, tmp_path):
    rollouts = _record(tmp_path / "r.h5", 6)
    reference = _invoke(["render", rollouts, "--out", tmp_path / "ref.h5", "--backend", render_backend])
    assert reference.exit_code == 0, reference.output
    out = tmp_path / "images.h5"
    parts = tmp_path / ".images.h5.parts"
    env = {**os.environ, **backend.backend_environment(render_backend), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "pplkit.cli.app", "render", str(rollouts), "--out", str(out)],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (parts.is_dir() and any(p.suffix == ".npz" and not p.name.startswith(".") for p in parts.iterdir())):
            assert proc.poll() is None and time.monotonic() < deadline, "the render ended before a unit was journaled"
            time.sleep(0.003)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, as a kill -9 of the session would
        proc.wait()
    assert not out.exists() and (parts / "manifest.json").is_file()
    changed = _invoke(["render", rollouts, "--out", out, "--size", "32", "--resume", "--backend", render_backend])
    assert changed.exit_code == 2 and "was written with different arguments" in changed.output
    fresh = _invoke(["render", rollouts, "--out", out, "--backend", render_backend])
    assert fresh.exit_code == 2 and "pass --resume to continue it" in fresh.output
    resumed = _invoke(["render", rollouts, "--out", out, "--resume", "--backend", render_backend])
    assert resumed.exit_code == 0, resumed.output
    assert "units resumed from the journal" in resumed.output
    with open_h5(out) as f, open_h5(tmp_path / "ref.h5") as g:
        assert read_attr(f, "content_sha256") == read_attr(g, "content_sha256")
    assert not parts.exists() and not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_bad_input_is_one_error_line_and_exit_2(files, render_backend, tmp_path):
    rollouts = files / "rollouts.h5"
    pendulum = _record(tmp_path / "pendulum.h5", 1, env_id="Pendulum-v1", policies="random")
    cases = [
        (["render", rollouts, "--camera", "nope", "--out", tmp_path / "a.h5", "--backend", render_backend],
         "camera 'nope' is not in the model of button-press-v3 — use one of"),
        (["render", pendulum, "--out", tmp_path / "a.h5"], "has no simulator states (steps/sim_state)"),
        (["render", rollouts, "--out", rollouts], "would overwrite the rollouts file it renders"),
        (["render", rollouts, "--out", tmp_path], "is a folder"),
        (["render", rollouts, "--out", tmp_path / "missing" / "a.h5"], "does not exist — create it first"),
        (["render", tmp_path / "nothing.h5", "--out", tmp_path / "a.h5"], "rollouts file"),
        (["render", rollouts, "--size", "0", "--out", tmp_path / "a.h5"], "--size must be in [1, 1024], got 0"),
        (["render", rollouts, "--quality", "best", "--out", tmp_path / "a.h5"], "--quality must be one of fast, full, got 'best'"),
        (["render", rollouts, "--backend", "vulkan", "--out", tmp_path / "a.h5"], "--backend must be one of egl, osmesa, got 'vulkan'"),
        (["render", rollouts, "--processes", "0", "--out", tmp_path / "a.h5"], "--processes must be ≥ 1, got 0"),
        (["render", rollouts, "--camera", "", "--out", tmp_path / "a.h5"], "the camera name is empty"),
        (["record", "--policies", "random", "--env", "Pendulum-v1", "--episodes", "1", "--render", "0", "--out",
          tmp_path / "b.h5"], "size must be in [1, 1024], got 0 (--render / --camera)"),
        (["render", files / "images.h5", "--out", tmp_path / "a.h5"], "is a images file; expected a rollouts"),
        (["record", "--policies", "random", "--env", "Pendulum-v1", "--episodes", "1", "--camera", "corner", "--out",
          tmp_path / "b.h5"], "--camera applies to --render"),
    ]
    for args, fragment in cases:
        result = _invoke(args)
        assert result.exit_code == 2, (args, result.output)
        lines = [ln for ln in result.output.splitlines() if ln.strip()]
        assert lines[-1].startswith("error: ") and fragment in lines[-1], (args, result.output)
        assert "Traceback" not in result.output
    assert not (tmp_path / "a.h5").exists() and not (tmp_path / ".a.h5.parts").exists()
    # record --render of an env without a MuJoCo model: refused before any work (fresh process: it picks the backend)
    done = _pplkit(["record", "--policies", "random", "--env", "Pendulum-v1", "--episodes", "1", "--render", "64",
                    "--out", str(tmp_path / "c.h5")], render_backend)
    assert done.returncode == 2 and "is not a MuJoCo env" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "c.h5").exists() and not (tmp_path / ".c.h5.parts").exists()


def test_units_are_whole_consecutive_episodes_independent_of_processes():
    rows = [np.arange(0, 500), np.arange(500, 520), np.arange(520, 530), np.zeros(0, np.int64), np.arange(600, 1100)]
    # 1,030 frames, at least 16 units where possible → at most 65 frames a unit; episode 3 has none: no unit
    assert split_units(rows, final=False) == [[0], [1, 2], [4]]
    # with final observations every episode has one frame more: 21 + 11 + 1 ≤ 65
    assert split_units(rows, final=True) == [[0], [1, 2, 3], [4]]
    assert split_units(rows, final=False, unit_frames=512, min_units=1) == [[0], [1, 2], [4]]
    assert split_units(rows, final=False, unit_frames=2000, min_units=1) == [[0, 1, 2, 4]]
    # 120 frames → at most 8 a unit: two episodes of 3 frames each
    assert split_units([np.arange(3)] * 40, final=False) == [[e, e + 1] for e in range(0, 40, 2)]


def _images_recipe(path: Path, images: str, env: str = "button-press-v3") -> Path:
    """A tiny recipe on the shipped button-press-v3 zoo (1 episode of 20 steps per policy) with ``images``."""
    zoo = REPO / "datasets" / "oracles" / "button-press-v3"
    path.write_text(f'[recipe]\nname = "img"\nenv = "{env}"\nseed = 0\n[oracle]\nzoo = "{zoo}"\n'
                    '[record]\npolicies = ["0.2", "oracle"]\nepisodes = 1\nmax_episode_steps = 20\nnum_envs = 1\n'
                    '[label]\noracle = "oracle"\nscores = ["reward"]\nsegments = 4\nsegment_length = 5\n'
                    f'{images}\n[export]\nformats = ["hdf5"]\n')
    return path


@pytest.mark.parametrize("images, fragment", [
    ('[images]\nsteps = "some"', "steps must be one of all, segments, got 'some' ([images]"),
    ("[images]\nsize = 0", "size must be in [1, 1024], got 0 ([images]"),
    ("[images]\nsise = 64", "did you mean 'size'?"),
    ('[images]\nquality = "best"', "quality must be one of fast, full, got 'best'"),
    ('[images]\nhide_goal = 1', "hide_goal = 1 is not true or false"),
    ('[images]\nsize = "big"', "size = 'big' is not an integer ([images]"),
])
def test_a_recipe_with_bad_images_options_is_refused_before_running(tmp_path, images, fragment):
    from pplkit.build.recipe import load_recipe

    with pytest.raises(PplkitError) as info:
        load_recipe(_images_recipe(tmp_path / "r.toml", images))
    assert fragment in info.value.message


def test_images_of_an_env_without_simulator_states_are_refused(tmp_path):
    from pplkit.build.recipe import load_recipe

    recipe = _images_recipe(tmp_path / "r.toml", "[images]\nsize = 64", env="Pendulum-v1")
    with pytest.raises(PplkitError, match="Pendulum-v1 is not a MuJoCo env"):
        load_recipe(recipe)


def test_a_build_renders_the_labelled_segments_after_labelling(render_backend, tmp_path):
    from pplkit.build.builder import build
    from pplkit.build.recipe import load_recipe
    from pplkit.storage.labels import read_labels

    recipe = load_recipe(_images_recipe(tmp_path / "r.toml", f'[images]\nsize = 32\nsteps = "segments"\nbackend = "{render_backend}"'))
    lines: list[str] = []
    result = build(recipe, tmp_path / "out", notify=lines.append)
    assert [s.stage for s in result.stages] == ["oracle", "record", "label", "images", "export"]
    images = read_images(result.files["images"], lazy=False)
    lb = read_labels(result.files["labels"])
    covered = sorted({int(s) + j for s, n in zip(lb.segment_step_index, lb.segment_length) for j in range(int(n))})
    np.testing.assert_array_equal(images.step_index, covered)
    assert images.image.shape == (len(covered), 32, 32, 3) and images.final_image is None
    # the export carries them: the dataset file's frames are the images file's
    carried = read_frames(result.files["hdf5"], lazy=False, kinds=("dataset",))
    np.testing.assert_array_equal(carried.step_index, covered)
    np.testing.assert_array_equal(carried.image, images.image)
    assert any(line.startswith("images: 32×32 from corner, the labelled segments") for line in lines)
    assert not any("does not carry images" in line for line in lines), lines
    again = build(recipe, tmp_path / "out")
    assert {s.stage: s.status for s in again.stages}["images"] == "skipped"


def test_rendering_while_recording_is_refused_on_an_executor(tmp_path):
    from pplkit.executor import LocalExecutor
    from pplkit.record import RecordConfig, random_behaviour, record_rollouts

    class Frames:  # a frame source that must never be asked for a frame
        size, attrs = 8, {}

        def check(self, env):
            raise AssertionError("checked")

        def renderer(self, env):
            raise AssertionError("asked for a renderer")

    import gymnasium as gym

    space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
    with pytest.raises(PplkitError, match="rendering while recording runs in this process"):
        record_rollouts(RecordConfig(policies=("random",), episodes=1), "Pendulum-v1", random_behaviour(space),
                        out=tmp_path / "r.h5", frames=Frames(), executor=LocalExecutor())
    assert list(tmp_path.iterdir()) == []


def _elsewhere_executor():
    """An executor whose units run "elsewhere" (``in_process = False``, as Ray's), here one after another."""
    from pplkit.executor import LocalExecutor

    class Elsewhere(LocalExecutor):
        in_process = False

        def __init__(self) -> None:
            super().__init__(parallelism=2)
            self.names: list[str] = []

        def run(self, units, on_result=None):
            self.names += [u.name for u in units]
            return super().run(units, on_result)

    return Elsewhere()


def test_units_on_an_executor_render_the_same_file_as_worker_processes(files, render_backend):
    """The path `pplkit build --ray` takes: each unit (render_unit) runs where the executor puts it and returns
    its frames; a unit in a process that has not chosen the backend renders in a child process of its own."""
    from pplkit.render.config import RenderConfig
    from pplkit.render.rollouts import render_rollouts

    config = RenderConfig(size=64, camera="corner", backend=render_backend)
    executor = _elsewhere_executor()
    result = render_rollouts(config, files / "rollouts.h5", files / "units.h5", executor=executor)
    assert executor.names and all(name.startswith("render unit ") for name in executor.names)
    assert result.n_units == len(executor.names) == 3 and result.rendered_frames == 63
    with open_h5(files / "images.h5") as f:
        assert result.content_sha256 == read_attr(f, "content_sha256")  # the workers' file, bit for bit


def test_full_quality_renders_shadows_the_fast_settings_leave_out(files, render_backend, tmp_path):
    from pplkit.render.config import RenderConfig
    from pplkit.render.rollouts import render_rollouts

    fast = render_rollouts(RenderConfig(size=16, backend=render_backend), files / "rollouts.h5", tmp_path / "fast.h5",
                           steps=[0, 7])
    full = render_rollouts(RenderConfig(size=16, quality="full", backend=render_backend), files / "rollouts.h5",
                           tmp_path / "full.h5", steps=[0, 7])
    a, b = read_images(tmp_path / "fast.h5", lazy=False), read_images(tmp_path / "full.h5", lazy=False)
    assert a.render["fast"] is True and b.render["fast"] is False and a.image.shape == b.image.shape == (2, 16, 16, 3)
    assert not np.array_equal(a.image, b.image) and fast.content_sha256 != full.content_sha256
