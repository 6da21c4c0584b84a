"""``python -m agents.ensemble`` (= ``balarm ensemble``): students of a distill run merged into one PPO model
(:mod:`agents.imitation.ensemble`)."""
from __future__ import annotations

import os

from .imitation.ensemble import build_parser, fit_member, main, merge  # noqa: F401

if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())
