# PPO for residual agents (`balarm train --residual ...`): the prior already acts, so exploration noise
# starts small (log_std_init -3.5, std 0.03 of the action range) and observations are normalised.
default: &default
  policy: 'MlpPolicy'
  n_envs: 32
  n_steps: 256
  batch_size: 512
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: lin_3e-4
  clip_range: 0.2
  ent_coef: 0.0
  max_grad_norm: 0.5
  vf_coef: 0.5
  policy_kwargs: "dict(log_std_init=-3.5, ortho_init=False, activation_fn=nn.Tanh, net_arch=dict(pi=[128, 128], vf=[128, 128]))"
  normalize: "{'norm_obs': True, 'norm_reward': True}"

BalArm-v0:
  <<: *default
  n_timesteps: !!float 3e6

BalArmFixedMass-v0:
  <<: *default
  n_timesteps: !!float 3e6

BalArmRandom-v0:
  <<: *default
  n_timesteps: !!float 3e6

BalArmRough-v0:
  <<: *default
  n_timesteps: !!float 3e6

BalArm-v1:
  <<: *default
  n_timesteps: !!float 3e6

BalArmFixedMass-v1:
  <<: *default
  n_timesteps: !!float 3e6

BalArmRandom-v1:
  <<: *default
  n_timesteps: !!float 3e6

BalArmRough-v1:
  <<: *default
  n_timesteps: !!float 3e6
