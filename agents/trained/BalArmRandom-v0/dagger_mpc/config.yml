algo: ppo
env_id: BalArmRandom-v0
env_kwargs:
  observe_action: true
seed: 0
normalize: true
residual: null
distill:
  teacher: mpc-oracle
  teacher_kwargs: {}
  rounds_done: 12
  labels: 590000
  train_seed0: 200000
  net_width: 256
  noise: 0.1
  label_iterations: 3
