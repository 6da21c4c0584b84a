"""Checkpoints of ``balarm train``: written atomically, pruned, and resumed from the newest complete one.

A checkpoint at N timesteps is ``checkpoints/ckpt_N_steps.zip`` (the model), with
``ckpt_vecnormalize_N_steps.pkl`` when the run normalises, and ``ckpt_replay_buffer_N_steps.pkl`` for
off-policy algorithms. Every file is written under a temporary name, flushed to disk and renamed, so a
file that exists is complete, whatever interrupts the writer; the model is written last, so a checkpoint
whose model exists has all its parts. Only the newest ``keep`` checkpoints are kept, and only the newest
keeps its replay buffer (it is the largest file by far: 64 MB for SAC's 300 000 transitions).
``ckpt_N_steps.json`` (written before the model) records how much of ``monitor.csv`` the checkpoint had
seen, so that a resume cuts the episodes recorded after it (:func:`cut_monitor`). A checkpoint is written
with SIGINT and SIGTERM held back (``runguard.critical``), and a write that fails (a full disk) removes
the parts of that checkpoint it had written.
"""
from __future__ import annotations

import io
import os
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["atomic_write", "atomic_save", "Checkpoint", "save_checkpoint", "list_checkpoints", "prune_checkpoints",
           "load_newest_complete", "cut_monitor"]

_NAME = re.compile(r"ckpt_(\d+)_steps\.zip$")
T = TypeVar("T")


@dataclass(frozen=True)
class Checkpoint:
    steps: int
    model: Path
    vecnormalize: Path
    replay_buffer: Path
    meta: Path


def _paths(ck_dir: Path, steps: int) -> Checkpoint:
    return Checkpoint(steps, ck_dir / f"ckpt_{steps}_steps.zip", ck_dir / f"ckpt_vecnormalize_{steps}_steps.pkl",
                      ck_dir / f"ckpt_replay_buffer_{steps}_steps.pkl", ck_dir / f"ckpt_{steps}_steps.json")


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """``write(tmp_path)`` then fsync and rename onto ``path``; a leftover ``*.tmp`` never counts."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_save(path: Path, save: Callable[[io.BufferedWriter], object]) -> None:
    """``save(fh)`` into a binary file, atomically (:func:`atomic_write`): SB3's ``model.save``,
    ``save_replay_buffer`` and ``np.savez`` take a file handle, so the temporary name needs no ``.zip``."""
    def write(p: Path) -> None:
        with open(p, "wb") as fh:
            save(fh)
    atomic_write(path, write)


def save_checkpoint(model: BaseAlgorithm, run: Path, off_policy: bool, keep: int = 3) -> Path:
    """Write a complete checkpoint of ``model`` atomically (signals held back), then prune to the newest ``keep``."""
    import json

    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    from . import runguard
    ck_dir = run / "checkpoints"
    ck_dir.mkdir(parents=True, exist_ok=True)
    ck = _paths(ck_dir, int(model.num_timesteps))
    venv = model.get_vec_normalize_env()
    monitor = run / "monitor.csv"
    meta = {"timesteps": ck.steps, "monitor_bytes": monitor.stat().st_size if monitor.exists() else None}
    with runguard.critical():
        runguard.point("checkpoint")
        try:
            if venv is not None:
                atomic_write(ck.vecnormalize, lambda p: venv.save(str(p)))
            if off_policy and isinstance(model, OffPolicyAlgorithm) and model.replay_buffer is not None:
                atomic_save(ck.replay_buffer, model.save_replay_buffer)
            atomic_write(ck.meta, lambda p: Path(p).write_text(json.dumps(meta)))
            atomic_save(ck.model, model.save)
        except BaseException:
            if not ck.model.exists():       # an incomplete checkpoint leaves none of its parts
                for f in (ck.vecnormalize, ck.replay_buffer, ck.meta):
                    f.unlink(missing_ok=True)
            raise
        prune_checkpoints(ck_dir, keep)
    return ck.model


def cut_monitor(monitor: Path, ck: Checkpoint) -> int:
    """Cut ``monitor.csv`` back to what checkpoint ``ck`` had seen (its recorded size; for an older checkpoint
    without one, the episodes whose lengths sum to at most its timesteps). Returns the episodes dropped."""
    import json
    if not monitor.exists():
        return 0
    data = monitor.read_bytes()
    size = None
    if ck.meta.exists():
        size = json.loads(ck.meta.read_text()).get("monitor_bytes")
    if size is None:   # header lines (# and the column names), then one row per episode: r, l, t, ...
        lines = data.splitlines(keepends=True)
        size, steps = 0, 0
        for i, ln in enumerate(lines):
            if i < 2 or not ln.strip():
                size += len(ln)
                continue
            steps += int(float(ln.split(b",")[1]))
            if steps > ck.steps:
                break
            size += len(ln)
    if size >= len(data):
        return 0
    dropped = sum(1 for ln in data[size:].splitlines() if ln.strip())
    with open(monitor, "rb+") as fh:
        fh.truncate(size)
    return dropped


def list_checkpoints(ck_dir: Path) -> list[Checkpoint]:
    """Checkpoints in ``ck_dir`` (those whose model file exists), newest first."""
    found = []
    for f in ck_dir.glob("ckpt_*_steps.zip") if ck_dir.exists() else ():
        m = _NAME.match(f.name)
        if m:
            found.append(_paths(ck_dir, int(m.group(1))))
    return sorted(found, key=lambda c: c.steps, reverse=True)


def prune_checkpoints(ck_dir: Path, keep: int) -> None:
    """Keep the newest ``keep`` checkpoints, and the replay buffer of the newest only."""
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    cks = list_checkpoints(ck_dir)
    for i, ck in enumerate(cks):
        doomed = [ck.replay_buffer] if i else []
        if i >= keep:
            doomed += [ck.model, ck.vecnormalize, ck.meta]
        for f in doomed:
            if f.exists():
                f.unlink()


def _problem(ck: Checkpoint, normalize: bool) -> str | None:
    """Why ``ck`` cannot be resumed from, or None."""
    try:
        with zipfile.ZipFile(ck.model) as z:
            bad = z.testzip()
        if bad is not None:
            return f"{ck.model.name} is corrupt (bad member {bad})"
    except (zipfile.BadZipFile, OSError) as e:
        return f"{ck.model.name} is not a complete model archive ({e})"
    if normalize and not ck.vecnormalize.exists():
        return f"its normalisation statistics {ck.vecnormalize.name} are missing"
    return None


def load_newest_complete(ck_dir: Path, load: Callable[[Checkpoint], T], normalize: bool, off_policy: bool,
                         log: Callable[[str], object] = print) -> tuple[Checkpoint, T]:
    """``load(checkpoint)`` on the newest checkpoint that is complete and loads; returns (checkpoint, result).

    Each checkpoint skipped is reported through ``log`` with the reason; ``load`` refusing an untrusted
    checkpoint (``agents.policy.UntrustedFileError``) ends the search. A checkpoint without its replay
    buffer (pruned, or an older run) is usable, but resuming from it says that the buffer starts empty.
    """
    from .policy import UntrustedFileError
    cks = list_checkpoints(ck_dir)
    if not cks:
        raise FileNotFoundError(f"no checkpoint found in {ck_dir}; nothing to resume")
    reasons = []
    for ck in cks:
        why = _problem(ck, normalize)
        if why is None:
            try:
                result = load(ck)
            except UntrustedFileError:   # refused before anything was unpickled: not a checkpoint to skip
                raise
            except Exception as e:  # a truncated pickle, a zip SB3 cannot read, ...
                why = f"it does not load ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        if why is not None:
            log(f"skipping checkpoint at {ck.steps} steps: {why}")
            reasons.append(f"{ck.steps}: {why}")
            continue
        if off_policy and not ck.replay_buffer.exists():
            log(f"checkpoint at {ck.steps} steps has no replay buffer ({ck.replay_buffer.name}); "
                "the replay buffer starts empty")
        return ck, result
    raise FileNotFoundError(f"no complete checkpoint in {ck_dir}: " + "; ".join(reasons))
