algo: ppo
env_id: BalArmRough-v0
env_kwargs:
  observe_action: true
  observe_commands: 2
  observe_ground: true
seed: 0
normalize: true
residual: null
distill:
  teacher: mpc-oracle
  teacher_kwargs:
    pitch_weight: 2.0
    action_rate_weight: 10.0
  rounds_done: 8
  labels: 270000
  train_seed0: 200000
  net_width: 256
  noise: 0.1
  label_iterations: 3
  shipped_round: 6
  shipped_labels: 240000
  shipped_eval:
    return: -9748.294625350754
    rms_pitch: 0.0033972808086446095
    max_abs_bounce: 0.0005940088990300544
    failures: 0.0
