"""Training and evaluation of stable-baselines3 agents on the BalArm environments."""
