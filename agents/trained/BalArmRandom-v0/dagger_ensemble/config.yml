algo: ppo
env_id: BalArmRandom-v0
env_kwargs:
  observe_action: true
seed: 0
normalize: true
residual: null
distill:
  teacher: mpc-oracle
  teacher_kwargs:
    pitch_weight: 2.0
  rounds_done: 12
  labels: 590000
  train_seed0: 200000
  net_width: 256
  noise: 0.1
  label_iterations: 3
ensemble:
  members: 3
  dagger_student: round 5 (best/)
  fit_seeds:
  - 1
  - 2
  epochs: 32
  batch_size: 512
  net_arch_pi:
  - 768
  - 768
