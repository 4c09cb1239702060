"""The support library: tabular MDPs, seeding, plotting, video, and the reference export."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlcourse import Trajectory, fast_mode, seed_everything
from rlcourse.export import export_all
from rlcourse.mdp import TabularMDP
from rlcourse.plotting import plot_learning_curve
from rlcourse.reference import lab01_mdps as reference
from tests.conftest import REPO

# --- TabularMDP ---------------------------------------------------------------------------------

def test_frozen_lake_model_rows_are_distributions_and_holes_and_goal_are_terminal():
    env = gym.make("FrozenLake-v1")
    mdp = TabularMDP.from_gym(env, gamma=0.99)
    env.close()
    assert (mdp.n_states, mdp.n_actions) == (16, 4)
    np.testing.assert_allclose(mdp.P.sum(axis=2), 1.0)
    assert sorted(np.flatnonzero(mdp.terminal)) == [5, 7, 11, 12, 15]
    assert mdp.initial[0] == 1.0
    # Slippery: from state 0 pushing right lands on 1 (1/3), 4 (1/3) or stays at 0 (1/3).
    np.testing.assert_allclose(mdp.P[0, 2, [0, 1, 4]], [1 / 3, 1 / 3, 1 / 3])
    # Only the step into the goal pays.
    assert mdp.R[14, 2, 15] == 1.0 and mdp.R.sum() == pytest.approx(mdp.R[:, :, 15].sum())


def test_terminal_states_absorb_with_zero_reward():
    mdp = TabularMDP.random(5, 3, seed=0, n_terminal=2)
    for s in (3, 4):
        np.testing.assert_array_equal(mdp.P[s, :, s], 1.0)
        np.testing.assert_array_equal(mdp.R[s], 0.0)


def test_random_mdp_is_reproducible_and_respects_branching():
    a = TabularMDP.random(6, 2, seed=3, branching=2)
    b = TabularMDP.random(6, 2, seed=3, branching=2)
    np.testing.assert_array_equal(a.P, b.P)
    assert ((a.P > 0).sum(axis=2) <= 2).all()
    assert not np.array_equal(a.P, TabularMDP.random(6, 2, seed=4, branching=2).P)


def test_cliff_walking_model_loads():
    env = gym.make("CliffWalking-v1")
    mdp = TabularMDP.from_gym(env)
    env.close()
    assert mdp.n_states == 48 and mdp.terminal[47]
    assert mdp.expected_reward().shape == (48, 4)


def test_mdp_arrays_are_read_only():
    mdp = TabularMDP.random(3, 2, seed=0)
    with pytest.raises(ValueError):
        mdp.P[0, 0, 0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"P": np.ones((2, 2, 3)) / 3, "R": np.zeros((2, 2, 3))}, "last axis"),
        ({"P": np.ones((2, 2, 2)), "R": np.zeros((2, 2, 2))}, "probability distribution"),
        ({"P": np.ones((2, 2, 2)) / 2, "R": np.zeros((2, 2))}, "R must have 3 dimensions"),
        ({"P": np.ones((2, 2, 2)) / 2, "R": np.zeros((2, 2, 2)), "gamma": 1.5}, "gamma must lie"),
    ],
)
def test_bad_mdp_arrays_are_rejected_with_the_argument_named(kwargs, message):
    args = {"gamma": 0.9, "terminal": np.zeros(2, dtype=bool), **kwargs}
    with pytest.raises(ValueError, match=message):
        TabularMDP(**args)


def test_from_gym_rejects_envs_without_a_model():
    env = gym.make("CartPole-v1")
    with pytest.raises(TypeError, match="env.unwrapped.P"):
        TabularMDP.from_gym(env)
    env.close()


# --- sampling -----------------------------------------------------------------------------------

def test_fast_mode_reads_the_environment(monkeypatch):
    monkeypatch.setenv("RLCOURSE_FAST", "1")
    assert fast_mode()
    monkeypatch.setenv("RLCOURSE_FAST", "0")
    assert not fast_mode()


def test_seed_everything_seeds_numpy_and_torch():
    seed_everything(5)
    a = (np.random.rand(), torch.rand(1).item())
    seed_everything(5)
    assert (np.random.rand(), torch.rand(1).item()) == a
    with pytest.raises(TypeError, match="seed must be an int"):
        seed_everything("5")


# --- reference (exported from the solution notebook) --------------------------------------------

def test_reference_modules_are_in_sync_with_the_solution_notebooks():
    stale = export_all(REPO, check=True)
    assert not stale, f"stale: {stale}; run `make export`"


def test_rollout_keeps_terminated_and_truncated_apart():
    env = gym.make("CartPole-v1")
    traj = reference.rollout(env, lambda obs: 1, max_steps=500, seed=0)
    assert isinstance(traj, Trajectory) and traj.terminated[-1] and not traj.truncated.any()
    traj = reference.rollout(env, lambda obs: int(obs @ [0, 0.5, 1, 1.5] > 0), 40, seed=0)
    assert len(traj) == 40 and traj.truncated[-1] and not traj.terminated.any()
    env.close()


@pytest.mark.parametrize(
    ("args", "error", "message"),
    [
        (("not an env", lambda o: 0, 10, 0), TypeError, "env must be a gymnasium.Env"),
        ((None, 3, 10, 0), TypeError, "env must be"),
        (("env", "policy", 10, 0), TypeError, "policy must be callable obs -> action, got str"),
        (("env", lambda o: 0, 0, 0), ValueError, "max_steps must be an int >= 1, got 0"),
        (("env", lambda o: 0, 2.5, 0), ValueError, "max_steps must be an int >= 1, got 2.5"),
    ],
)
def test_rollout_rejects_bad_input_naming_the_argument(args, error, message):
    env = gym.make("CartPole-v1")
    args = (env if args[0] == "env" else args[0], *args[1:])
    with pytest.raises(error, match=message):
        reference.rollout(*args)
    env.close()


def test_estimate_return_needs_two_episodes():
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="n_episodes must be an int >= 2, got 1"):
        reference.estimate_return(env, lambda o: 0, 1, 10, 0)
    env.close()


def test_distributions_reject_bad_shapes():
    with pytest.raises(TypeError, match="logits must be a tensor"):
        reference.Categorical([0.0, 1.0])
    with pytest.raises(ValueError, match="log_std must be a tensor of shape"):
        reference.DiagGaussian(torch.zeros(3), torch.zeros(2))


def test_policies_plug_into_rollout_and_are_seeded():
    env = gym.make("CartPole-v1")
    a = reference.rollout(env, reference.CategoricalPolicy(4, 2, seed=1).act, 50, seed=0)
    b = reference.rollout(env, reference.CategoricalPolicy(4, 2, seed=1).act, 50, seed=0)
    np.testing.assert_array_equal(a.actions, b.actions)
    env.close()
    env = gym.make("InvertedPendulum-v5")
    traj = reference.rollout(env, reference.GaussianPolicy(4, 1, seed=0).act, 20, seed=0)
    assert traj.actions.shape == (len(traj), 1)
    env.close()


def test_cem_rejects_an_empty_elite():
    with pytest.raises(ValueError, match="elite_frac"):
        reference.cross_entropy_method(lambda t: 0.0, 2, 1, population=10, elite_frac=0.01)


# --- plotting and video -------------------------------------------------------------------------

def test_learning_curve_labels_steps_and_draws_a_band_for_several_runs():
    import matplotlib

    matplotlib.use("Agg")
    ax = plot_learning_curve([0, 10, 20], [[1, 2, 3], [3, 4, 5]], label="a", target=4)
    assert ax.get_xlabel() == "environment steps"
    assert len(ax.collections) == 1  # the +-1 std band
    with pytest.raises(ValueError, match="returns must have shape"):
        plot_learning_curve([0, 1], [1, 2, 3])


def test_video_frames_keep_float_brightness_and_are_padded_not_resized(tmp_path):
    import imageio.v2 as imageio

    from rlcourse.video import as_video_frames, show_video

    unit = np.full((2, 5, 7, 3), 0.5)  # MinAtar renders floats in [0, 1]
    frames = as_video_frames(unit)
    assert frames.dtype == np.uint8 and frames.shape == (2, 6, 8, 3)
    assert (frames[:, :5, :7] == 128).all() and (frames[:, 5:, :] == 0).all()
    assert (as_video_frames(np.full((1, 2, 2, 3), 200.0)) == 200).all()
    atari = np.random.default_rng(0).integers(0, 256, size=(4, 210, 160, 3), dtype=np.uint8)
    assert as_video_frames(atari).shape == atari.shape
    with pytest.raises(ValueError, match="NaN"):
        as_video_frames(np.full((1, 2, 2, 3), np.nan))
    # The encoded video keeps Atari's size: decode it and look.
    import base64
    import re

    html = show_video(atari, fps=30).data
    data = base64.b64decode(re.search(r"base64,([^\"]+)", html).group(1))
    path = tmp_path / "atari.mp4"
    path.write_bytes(data)
    decoded = imageio.mimread(path)
    assert np.asarray(decoded[0]).shape == (210, 160, 3) and len(decoded) == 4


@pytest.mark.slow
def test_mujoco_episode_renders_headless_to_an_inline_mp4():
    from rlcourse.video import record_episode, show_video

    frames, total = record_episode("InvertedPendulum-v5", lambda obs: np.zeros(1), seed=0,
                                   max_steps=10)
    assert frames.shape[0] == 11 and frames.shape[-1] == 3 and frames.dtype == np.uint8
    assert frames.std() > 0, "the frames are blank"
    assert total > 0
    html = show_video(frames, fps=30).data
    assert html.startswith("<video") and "data:video/mp4;base64," in html
    with pytest.raises(TypeError, match="env_id must be a gymnasium id"):
        record_episode(gym.make("CartPole-v1"), lambda obs: 0)


def test_run_many_gives_each_task_the_answer_it_gives_alone_in_order():
    """Parallel runs (in spawned processes) answer exactly what serial ones do, task by task."""
    from rlcourse import run_many

    tasks = [{"n_states": 4 + k, "n_actions": 2, "seed": k} for k in range(3)]
    parallel = run_many(TabularMDP.random, tasks, workers=2)
    serial = run_many(TabularMDP.random, tasks, workers=1)
    assert len(parallel) == len(serial) == 3
    for (a, wall, cpu), (b, _, _), task in zip(parallel, serial, tasks, strict=True):
        assert a.n_states == task["n_states"] and wall >= 0 and cpu >= 0
        np.testing.assert_array_equal(a.P, b.P)
        np.testing.assert_array_equal(a.R, b.R)


def test_episode_logs_become_curves_and_a_sample_efficiency():
    from rlcourse.plotting import binned_returns, fill_gaps, steps_to

    curve = binned_returns([5, 8, 25, 39], [1.0, 3.0, 10.0, 20.0], np.array([0, 10, 20, 30, 40]))
    np.testing.assert_allclose(curve, [2.0, np.nan, 10.0, 20.0])
    np.testing.assert_allclose(fill_gaps(curve), [2.0, 2.0, 10.0, 20.0])
    np.testing.assert_allclose(fill_gaps([np.nan, 4.0, np.nan]), [4.0, 4.0, 4.0])
    returns = [100.0] * 5 + [500.0] * 12
    ends = np.arange(1, 18) * 20
    # The 10 returns ending at episode 15 (index 14) are the first to average >= 475.
    assert steps_to(ends, returns) == ends[14]
    assert steps_to(ends, [100.0] * 17) is None and steps_to(ends[:3], returns[:3]) is None


def test_make_export_writes_what_is_committed_and_follows_a_changed_notebook(tmp_path):
    """`make export`'s first command, run on a copy of the checkout: unchanged notebooks give
    the committed reference modules byte for byte; a changed answer cell changes its module;
    the target runs exactly the two commands whose --check forms the suite runs elsewhere."""
    import shutil
    import subprocess
    import sys

    copy = tmp_path / "checkout"
    for part in ("solutions", "src"):
        shutil.copytree(REPO / part, copy / part, ignore=shutil.ignore_patterns("__pycache__"))
    reference_dir = copy / "src" / "rlcourse" / "reference"
    before = {p.name: p.read_bytes() for p in reference_dir.glob("lab*.py")}
    run = [sys.executable, "-m", "rlcourse.export", "--root", str(copy)]
    subprocess.run(run, check=True, capture_output=True, timeout=600)
    after = {p.name: p.read_bytes() for p in reference_dir.glob("lab*.py")}
    assert after == before and len(before) >= 8
    notebook = copy / "solutions" / "lab05_bellman" / "lab05_bellman.ipynb"
    text = notebook.read_text()
    assert text.count("return q - v_from_q(q, pi)[:, None]") == 1
    notebook.write_text(text.replace("return q - v_from_q(q, pi)[:, None]",
                                     "return q - v_from_q(q, pi)[:, None]  # changed"))
    subprocess.run(run, check=True, capture_output=True, timeout=600)
    changed = (reference_dir / "lab05_bellman.py").read_text()
    assert "return q - v_from_q(q, pi)[:, None]  # changed" in changed
    dry = subprocess.run(["make", "-n", "--no-print-directory", "-o", ".venv/.rlcourse-installed",
                          "export"], cwd=REPO, capture_output=True, text=True, timeout=60)
    # (Their --check forms run as test_reference_modules_are_in_sync_with_the_solution_notebooks
    # and tests/test_oracles.py::test_the_recorded_answers_are_what_the_oracles_give_now.)
    assert dry.stdout.split("\n")[:2] == [".venv/bin/python -m rlcourse.export",
                                          ".venv/bin/python -m rlcourse.checks.oracles"], dry.stdout


def test_make_clean_removes_builds_and_caches_and_keeps_work_and_the_course(tmp_path):
    import shutil
    import subprocess

    shutil.copy(REPO / "Makefile", tmp_path / "Makefile")
    for folder in ("build/site", ".pytest_cache", "work/lab01_mdps", "solutions", "labs"):
        (tmp_path / folder).mkdir(parents=True)
    for path in ("build/site/index.html", "gradebook.db", "work/lab01_mdps/lab01_mdps.ipynb",
                 "solutions/x.ipynb", "labs/x.ipynb"):
        (tmp_path / path).write_text("x")
    subprocess.run(["make", "--no-print-directory", "clean"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=60)
    assert not (tmp_path / "build").exists() and not (tmp_path / ".pytest_cache").exists()
    assert not (tmp_path / "gradebook.db").exists()
    for kept in ("work/lab01_mdps/lab01_mdps.ipynb", "solutions/x.ipynb", "labs/x.ipynb"):
        assert (tmp_path / kept).read_text() == "x", kept


def test_make_refuses_a_python_that_is_not_3_11_and_says_which_to_use(tmp_path):
    """The venv's first step: a python3 that reports 3.10 stops make before anything is
    installed, with the version it found and the command to run instead."""
    import shutil
    import subprocess
    import sys

    shutil.copy(REPO / "Makefile", tmp_path / "Makefile")
    for name in ("requirements.txt", "pyproject.toml"):
        shutil.copy(REPO / name, tmp_path / name)
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import sys\nsys.version_info = (3, 10, 14, 'final', 0)\n")
    fake = tmp_path / "python3.10"
    fake.write_text(f"#!/bin/sh\nPYTHONPATH={site} exec {sys.executable} \"$@\"\n")
    fake.chmod(0o755)
    result = subprocess.run(["make", "--no-print-directory", f"PYTHON={fake}", "VENV=venv",
                             "setup"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode != 0
    assert "Python 3.11 is required" in result.stderr and "is 3.10" in result.stderr, \
        result.stdout[-2000:] + result.stderr[-2000:]
    assert "make PYTHON=python3.11" in result.stderr
    assert not (tmp_path / "venv").exists(), "a venv was made before the version was checked"


def test_the_venv_is_rebuilt_when_the_pins_or_the_install_steps_change(tmp_path):
    """A reused checkout's .venv is not trusted after a change to what installs it: make
    sees the stamp out of date when requirements.txt, pyproject.toml or the Makefile (its
    pip steps) is newer, and up to date otherwise."""
    import os
    import shutil
    import subprocess

    for name in ("Makefile", "requirements.txt", "pyproject.toml"):
        shutil.copy(REPO / name, tmp_path / name)
    stamp = tmp_path / "venv" / ".rlcourse-installed"
    stamp.parent.mkdir()
    stamp.touch()
    later = stamp.stat().st_mtime + 10
    os.utime(stamp, (later, later))

    def up_to_date() -> bool:
        done = subprocess.run(["make", "-q", "VENV=venv", "venv/.rlcourse-installed"],
                              cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert done.returncode in (0, 1), done.stdout + done.stderr
        return done.returncode == 0

    assert up_to_date()
    for name in ("Makefile", "requirements.txt", "pyproject.toml"):
        newer = later + 10
        os.utime(tmp_path / name, (newer, newer))
        assert not up_to_date(), f"a newer {name} did not rebuild the venv"
        os.utime(tmp_path / name, (later - 20, later - 20))
    assert up_to_date()
