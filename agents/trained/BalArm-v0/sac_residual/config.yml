algo: sac
env_id: BalArm-v0
env_kwargs: {}
seed: 0
n_envs: 1
n_timesteps: 150000
hyperparams:
  policy: MlpPolicy
  learning_rate: 0.0003
  buffer_size: 300000
  batch_size: 256
  ent_coef: auto
  gamma: 0.99
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  use_sde: true
  policy_kwargs: dict(log_std_init=-3, net_arch=[256, 256])
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  n_timesteps: 200000.0
normalize: true
train_seed0: 200000
eval_seed0: 500000
threads: 1
residual: passive
residual_scale: 1.0
versions:
  python: 3.11.7
  balarm_env: 0.1.0
  stable_baselines3: 2.9.2
  gymnasium: 1.4.0
  torch: 2.13.0+cpu
