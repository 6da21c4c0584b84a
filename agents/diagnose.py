"""``python -m agents.diagnose`` (= ``balarm diagnose``): a distilled student against its teacher and the two hybrids
(:mod:`agents.imitation.diagnose`)."""
from __future__ import annotations

from .imitation.diagnose import Hybrid, diagnose, main  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
