"""``python -m agents.distill`` (= ``balarm distill``): DAgger from an MPC teacher (:mod:`agents.imitation.distill`).

The code lives in :mod:`agents.imitation`; this module keeps the command and its names where they were.
"""
from __future__ import annotations

import os

from .imitation.collect import collect, collect_parallel, worker_pool  # noqa: F401
from .imitation.distill import build_parser, main  # noqa: F401
from .imitation.rundir import best_score, held_out_score, plot_progress, read_progress, references  # noqa: F401
from .imitation.student import fit, load_normalize, load_student, make_student  # noqa: F401

if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    raise SystemExit(main())
