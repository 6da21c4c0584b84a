"""Training and evaluation of stable-baselines3 agents on the BalArm environments.

``agents`` and ``baselines`` are generic top-level names (OpenAI Baselines installs a ``baselines``
too). Importing ``agents`` checks that the ``baselines`` it will use is BalArm's, and says which file it
found otherwise (README, "Package names")."""
from ._clash import check_siblings

check_siblings()
