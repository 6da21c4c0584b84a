"""Videos of one episode (rgb_array rendering), written as GIF or MP4; ``balarm video`` is the command."""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import gymnasium as gym
    import numpy as np

__all__ = ["FORMATS", "check_video_path", "record", "save"]

FORMATS = (".gif", ".mp4")


def check_video_path(out: str | Path) -> Path:
    """``out`` as a Path if its suffix is a format :func:`save` writes, it can be written, and the writer
    for its format is installed; else a one-line ValueError saying which (checked before recording)."""
    import importlib.util

    from ._paths import output_problem
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        got = repr(out.suffix) if out.suffix else "no suffix"
        raise ValueError(f"cannot write {out}: the video formats are {', '.join(FORMATS)} (mp4 needs "
                         f"imageio-ffmpeg), got {got}")
    for module, what in (("imageio", "imageio"), ("imageio_ffmpeg", "imageio-ffmpeg")):
        if (module == "imageio" or out.suffix.lower() == ".mp4") and importlib.util.find_spec(module) is None:
            raise ValueError(f"cannot write {out}: {out.suffix.lower()[1:].upper()} needs {what}, in the [render] "
                             "extra: pip install 'balarm_env[render]'")
    problem = output_problem(out, "file")
    if problem:
        raise ValueError(problem)
    return out


def record(policy: Any, env_id: str, seed: int = 0, every: int = 4) -> list[np.ndarray]:
    """Frames of one episode of ``policy`` (an object with ``predict``): after the reset and every ``every`` steps."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import gymnasium as gym

    from .evaluation import run_episode, with_observation_kwargs
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    env = gym.make(env_id, render_mode="rgb_array", **with_observation_kwargs(policy, None))
    frames: list[Any] = []   # what env.render() gives: (H, W, 3) uint8 arrays

    def grab(e: gym.Env[Any, Any], k: int) -> None:
        if k % every == 0:
            frames.append(e.render())

    try:
        run_episode(env, policy, seed, on_step=grab)
    finally:
        env.close()
    return frames


def save(frames: list[Any], out: str | Path, fps: float) -> Path:
    """Write frames to ``out``: ``.gif``, or ``.mp4`` (needs imageio-ffmpeg)."""
    import imageio.v2 as imageio
    out = check_video_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".gif":
        imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(out, frames, fps=fps)
    return out
