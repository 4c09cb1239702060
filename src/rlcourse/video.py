"""Render an episode headless and show it inline in a notebook.

Rendering costs about 1000x a physics step, so render only for evaluation videos. MuJoCo
renders through EGL (``MUJOCO_GL=egl``), which needs no display; this module sets it when
the variable is unset, before MuJoCo is first imported.
"""

from __future__ import annotations

import base64
import os
import tempfile
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["as_video_frames", "record_episode", "show_video", "play"]


def as_video_frames(frames) -> np.ndarray:
    """RGB frames as an H.264 encoder takes them: uint8, with even height and width.

    Float frames are read as intensities in ``[0, 1]`` when none exceeds 1 (MinAtar renders
    that way), else as ``[0, 255]``; casting them straight to uint8 would turn ``[0, 1]`` into
    black. An odd height or width gets one black row or column (H.264's 4:2:0 chroma needs even
    sizes), so frames are padded, never resized (Atari's 210 x 160 stays as it is).

    Args:
        frames: ``(T, height, width, 3)``, uint8 or float.

    Returns:
        ``(T, height', width', 3)`` uint8, ``height'`` and ``width'`` even.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must have shape (T, height, width, 3), got {frames.shape}")
    if np.issubdtype(frames.dtype, np.floating) or frames.dtype == bool:
        values = frames.astype(np.float64)
        if not np.isfinite(values).all():
            raise ValueError("frames hold NaN or infinite values")
        scale = 255.0 if values.size and values.max() <= 1.0 else 1.0
        frames = np.clip(np.rint(values * scale), 0, 255).astype(np.uint8)
    elif frames.dtype != np.uint8:
        frames = np.clip(frames, 0, 255).astype(np.uint8)
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    return frames


def record_episode(
    env_id: str,
    policy: Callable[[np.ndarray], object],
    *,
    seed: int = 0,
    max_steps: int = 1000,
    env_kwargs: dict | None = None,
) -> tuple[np.ndarray, float]:
    """Run one episode with ``render_mode="rgb_array"`` and return its frames.

    The env is made here and always closed here, even if the policy raises, so EGL does not
    complain at interpreter exit.

    Args:
        env_id: a registered gymnasium id, for example ``"InvertedPendulum-v5"``.
        policy: maps an observation to an action.
        seed: passed to ``env.reset``.
        max_steps: stop after this many steps even if the episode goes on.
        env_kwargs: extra keyword arguments for ``gymnasium.make``.

    Returns:
        ``(frames, total_reward)`` with frames of shape ``(T + 1, height, width, 3)`` uint8.
    """
    frames, total, _ = _record(env_id, policy, seed, max_steps, env_kwargs)
    return frames, total


def _record(env_id, policy, seed, max_steps, env_kwargs) -> tuple[np.ndarray, float, str]:
    """Frames, total reward, and how the episode ended, in words."""
    import gymnasium as gym

    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a gymnasium id string, got {type(env_id).__name__}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    env = gym.make(env_id, render_mode="rgb_array", **(env_kwargs or {}))
    ending = f"cut off by max_steps={max_steps} (truncated)"
    try:
        obs, _ = env.reset(seed=seed)
        frames = [env.render()]
        total = 0.0
        for _ in range(max_steps):
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            frames.append(env.render())
            if terminated:
                ending = "terminated"
                break
            if truncated:
                ending = "truncated by the env's time limit"
                break
    finally:
        env.close()
    return as_video_frames(np.stack(frames)), total, ending


def show_video(frames: np.ndarray, fps: int = 30, width: int = 360):
    """Encode frames as an H.264 MP4 and return an inline HTML ``<video>`` element.

    Args:
        frames: ``(T, height, width, 3)``, uint8 or float (see :func:`as_video_frames`).
        fps: frames per second of playback.
        width: display width in pixels.

    Returns:
        An ``IPython.display.HTML`` object; make it the last expression of a cell.
    """
    import imageio.v2 as imageio
    from IPython.display import HTML

    frames = as_video_frames(frames)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "episode.mp4")
        # macro_block_size=1: imageio would otherwise resize to multiples of 16.
        imageio.mimwrite(path, list(frames), fps=fps, codec="libx264", macro_block_size=1,
                         pixelformat="yuv420p", ffmpeg_log_level="error")
        with open(path, "rb") as f:
            data = base64.b64encode(f.read()).decode("ascii")
    return HTML(
        f'<video width="{width}" controls autoplay loop muted playsinline '
        f'src="data:video/mp4;base64,{data}"></video>'
    )


def play(env_id: str, policy: Callable[[np.ndarray], object], *, seed: int = 0,
         max_steps: int = 1000, fps: int = 30, env_kwargs: dict | None = None):
    """Record one episode of ``policy`` on ``env_id`` and return it as an inline video."""
    frames, total, ending = _record(env_id, policy, seed, max_steps, env_kwargs)
    print(f"{env_id}: {len(frames) - 1} steps, return {total:.1f}, {ending}")
    return show_video(frames, fps=fps)
