"""Videos of one episode (rgb_array rendering), written as GIF or MP4; ``balarm video`` is the command."""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["FORMATS", "check_video_path", "record", "save"]

FORMATS = (".gif", ".mp4")


def check_video_path(out: str | Path) -> Path:
    """``out`` as a Path if its suffix is a format :func:`save` writes, else a ValueError saying which."""
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        got = repr(out.suffix) if out.suffix else "no suffix"
        raise ValueError(f"cannot write {out}: the video formats are {', '.join(FORMATS)} (mp4 needs "
                         f"imageio-ffmpeg), got {got}")
    return out


def record(policy, env_id: str, seed: int = 0, every: int = 4) -> list:
    """Frames of one episode of ``policy`` (an object with ``predict``): after the reset and every ``every`` steps."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import gymnasium as gym

    from .evaluation import run_episode, with_observation_kwargs
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    env = gym.make(env_id, render_mode="rgb_array", **with_observation_kwargs(policy, None))
    frames: list = []

    def grab(e, k):
        if k % every == 0:
            frames.append(e.render())

    try:
        run_episode(env, policy, seed, on_step=grab)
    finally:
        env.close()
    return frames


def save(frames: list, out: str | Path, fps: float) -> Path:
    """Write frames to ``out``: ``.gif``, or ``.mp4`` (needs imageio-ffmpeg)."""
    import imageio.v2 as imageio
    out = check_video_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".gif":
        imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(out, frames, fps=fps)
    return out
