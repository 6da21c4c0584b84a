# SAC hyperparameters in the rl-baselines3-zoo format, keyed by env id.
# `python -m rl_zoo3.train --algo sac --env BalArm-v0 --gym-packages balarm_env --conf-file agents/hyperparams/sac.yml`
# and `balarm train --algo sac --env BalArm-v0` both read this file.
default: &default
  policy: 'MlpPolicy'
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  ent_coef: 'auto'
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  use_sde: True
  policy_kwargs: "dict(log_std_init=-3, net_arch=[256, 256])"
  normalize: "{'norm_obs': True, 'norm_reward': False}"

BalArm-v0:
  <<: *default
  n_timesteps: !!float 2e5

BalArmFixedMass-v0:
  <<: *default
  n_timesteps: !!float 2e5

BalArmRandom-v0:
  <<: *default
  n_timesteps: !!float 3e5

BalArmRough-v0:
  <<: *default
  n_timesteps: !!float 3e5

# v1: the reward normalised (VecNormalize norm_reward): a failure costs about 6.9e6 there, a surviving step
# 1 to 1000, and SAC learnt to survive only with it (docs/training.md, "Why plain RL failed").
BalArm-v1:
  <<: *default
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_timesteps: !!float 2e5

BalArmFixedMass-v1:
  <<: *default
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_timesteps: !!float 2e5

BalArmRandom-v1:
  <<: *default
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_timesteps: !!float 1.5e5

BalArmRough-v1:
  <<: *default
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_timesteps: !!float 3e5
