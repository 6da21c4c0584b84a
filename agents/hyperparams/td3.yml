# TD3 hyperparameters in the rl-baselines3-zoo format, keyed by env id.
default: &default
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  buffer_size: 300000
  batch_size: 256
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  noise_type: 'normal'
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"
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

BalArm-v1:
  <<: *default
  n_timesteps: !!float 2e5

BalArmFixedMass-v1:
  <<: *default
  n_timesteps: !!float 2e5

BalArmRandom-v1:
  <<: *default
  n_timesteps: !!float 3e5

BalArmRough-v1:
  <<: *default
  n_timesteps: !!float 3e5
