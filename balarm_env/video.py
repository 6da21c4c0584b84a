"""``balarm video``: write a GIF or MP4 of one episode of a policy (rgb_array rendering)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="balarm video", description=__doc__)
    ap.add_argument("--policy", default="pi-hydraulic", help="controller name or saved-model path")
    ap.add_argument("--env", default="BalArm-v0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=4, help="keep every k-th step (100 Hz / k frames per s)")
    ap.add_argument("--out", default="results/episode.gif", help=".gif or .mp4 (mp4 needs imageio-ffmpeg)")
    a = ap.parse_args(argv)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import gymnasium as gym
    import imageio.v2 as imageio

    from .evaluation import resolve_policy
    policy = resolve_policy(a.policy, a.env)
    env = gym.make(a.env, render_mode="rgb_array")
    if callable(getattr(policy, "bind", None)):   # mpc-oracle reads the true task from its env
        policy.bind(env)
    obs, _ = env.reset(seed=a.seed)
    frames = [env.render()]
    state, k = None, 0
    start = [True]
    while True:
        act, state = policy.predict(obs, state=state, episode_start=start, deterministic=True)
        start = [False]
        obs, _r, term, trunc, _ = env.step(act)
        k += 1
        if k % a.every == 0:
            frames.append(env.render())
        if term or trunc:
            break
    env.close()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fps = 100 / a.every
    if out.suffix == ".gif":
        imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(out, frames, fps=fps)
    print(f"wrote {out} ({len(frames)} frames, {fps:g} fps)")
    return 0
