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
  rounds_done: 15
  labels: 650000
  train_seed0: 200000
  net_width: 256
  noise: 0.1
  label_iterations: 10
ensemble:
  members: 3
  dagger_student: round 12 (best/)
  fit_seeds:
  - 1
  - 2
  epochs: 32
  batch_size: 512
  net_arch_pi:
  - 768
  - 768
