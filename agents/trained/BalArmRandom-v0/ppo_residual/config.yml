algo: ppo
env_id: BalArmRandom-v0
env_kwargs: {}
seed: 0
n_envs: 32
n_timesteps: 3000000
hyperparams:
  policy: MlpPolicy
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
  policy_kwargs: dict(log_std_init=-3.5, ortho_init=False, activation_fn=nn.Tanh,
    net_arch=dict(pi=[128, 128], vf=[128, 128]))
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  n_timesteps: 3000000.0
normalize: true
train_seed0: 200000
eval_seed0: 500000
threads: 1
residual: pi-fixed
residual_scale: 0.5
versions:
  python: 3.11.7
  balarm_env: 0.1.0
  stable_baselines3: 2.9.2
  gymnasium: 1.2.2
  torch: 2.13.0+cpu
