"""Argument types shared by the ``balarm`` subcommands: each rejects a bad value with a one-line error."""
from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import TypeVar

from balarm_env._paths import dir_arg, file_arg

__all__ = ["checked", "nonneg_int", "pos_int", "json_object", "writable_path", "writable_dir"]

T = TypeVar("T", int, float)


def checked(convert: Callable[[str], T], ok: Callable[[T], bool], expected: str) -> Callable[[str], T]:
    """An argument type: ``convert(text)``, refused in one line (``expected <expected>, got ...``: the text
    if it does not convert, else the value) unless ``ok`` of it."""
    def parse(text: str) -> T:
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            shown = format(v, "g") if isinstance(v, float) else v
            raise argparse.ArgumentTypeError(f"expected {expected}, got {shown}")
        return v
    return parse


nonneg_int = checked(int, lambda v: v >= 0, "a non-negative integer")


def pos_int(text: str) -> int:
    v = nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not valid JSON ({e.msg} at position {e.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object, got {type(value).__name__}")
    return value


# A file or directory the command writes at the end of its run, checked before the run starts (a
# read-only filesystem, a missing permission or a directory that cannot be created, named in one line).
writable_path = file_arg
writable_dir = dir_arg
