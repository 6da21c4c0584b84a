"""Training and evaluation of stable-baselines3 agents on the BalArm environments.

``agents`` and ``baselines`` are generic top-level names (OpenAI Baselines installs a ``baselines``
too). Importing ``agents`` checks that the ``baselines`` it will use is BalArm's, and says which file it
found otherwise (docs/layout.md, "Package names").

The shipped agents, wherever the package is installed: ``shipped_agent("BalArm-v0/dagger_mpc")`` gives
its directory and files (``.files["model.zip"]``, ``.files["vecnormalize.pkl"]``), its env id and env
keywords, its benchmark scores, and ``.load()`` (the SB3 model and its env keywords) and
``.vecnormalize(venv)`` (SB3's VecNormalize with its statistics, read without unpickling);
``shipped_agents()`` lists them (``balarm agents`` prints them)."""
from ._clash import check_siblings

check_siblings()

from .ship import ShippedAgent, shipped_agent, shipped_agents

__all__ = ["ShippedAgent", "shipped_agent", "shipped_agents"]
