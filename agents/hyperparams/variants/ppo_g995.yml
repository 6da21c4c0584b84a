# PPO as agents/hyperparams/ppo.yml with one change, gamma 0.995 (a 2 s horizon): the discount diagnosis of docs/training.md.
default: &default
  policy: 'MlpPolicy'
  n_envs: 16
  n_steps: 512
  batch_size: 256
  n_epochs: 10
  gamma: 0.995
  gae_lambda: 0.95
  learning_rate: lin_3e-4
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  vf_coef: 0.5
  use_sde: True
  sde_sample_freq: 4
  policy_kwargs: "dict(log_std_init=-2, ortho_init=False, activation_fn=nn.Tanh, net_arch=dict(pi=[128, 128], vf=[128, 128]))"
  normalize: "{'norm_obs': True, 'norm_reward': True}"

BalArm-v0:
  <<: *default
  n_timesteps: !!float 2e6

BalArmFixedMass-v0:
  <<: *default
  n_timesteps: !!float 2e6

BalArmRandom-v0:
  <<: *default
  n_timesteps: !!float 4e6

BalArmRough-v0:
  <<: *default
  n_timesteps: !!float 4e6

BalArm-v1:
  <<: *default
  n_timesteps: !!float 2e6

BalArmFixedMass-v1:
  <<: *default
  n_timesteps: !!float 2e6

BalArmRandom-v1:
  <<: *default
  n_timesteps: !!float 4e6

BalArmRough-v1:
  <<: *default
  n_timesteps: !!float 4e6
