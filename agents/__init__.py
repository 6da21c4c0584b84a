"""Training and evaluation of stable-baselines3 agents on the BalArm environments.

``agents`` and ``baselines`` are generic top-level names (OpenAI Baselines installs a ``baselines``
too). Importing ``agents`` checks that the ``baselines`` it will use is BalArm's, and says which file it
found otherwise (docs/layout.md, "Package names").

The shipped agents, wherever the package is installed: ``shipped_agent("BalArm-v0/dagger_mpc")`` gives
its directory and files (``.files["model.zip"]``, ``.files["vecnormalize.pkl"]``), its env id and env
keywords, its benchmark scores, and ``.load()`` (the SB3 model and its env keywords) and
``.vecnormalize(venv)`` (SB3's VecNormalize with its statistics, read without unpickling);
``shipped_agents()`` lists them (``balarm agents`` prints them)."""
import warnings

from ._clash import check_siblings

check_siblings()

# The commands run the v0 ids where their published results were measured on them (the benchmark's rows, the
# robustness sweep, the shipped agents): Gymnasium's "out of date, upgrade to v1" notice would then be noise on
# every command's stderr (whose last line is its verdict), so the commands leave it out; a user's own
# gym.make("BalArm-v0") outside them still shows it. (gymnasium.logger first: importing it puts its own
# "once" filter for gymnasium's deprecations in front of the filters, which would win over this one.)
import gymnasium.logger  # noqa: F401

warnings.filterwarnings("ignore", message=r".*The environment BalArm\w*-v0 is out of date", category=DeprecationWarning)

from .ship import ShippedAgent, shipped_agent, shipped_agents

__all__ = ["ShippedAgent", "shipped_agent", "shipped_agents"]
