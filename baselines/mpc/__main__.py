"""``python -m baselines.mpc``: the MPCs' bench and demo (:func:`baselines.mpc.bench.main`)."""
from .bench import main

raise SystemExit(main(prog="python -m baselines.mpc"))
