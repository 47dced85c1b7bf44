# TD3 defaults per env. Actions are rescaled to [-1, 1].
# n_envs 1: an off-policy step is its gradient steps (train_freq = gradient_steps, one
# update per env step): TD3 ran at 248-267 steps/s on the arm through qp with --vec native
# and --vec dummy alike (2026-12-24, 2-vCPU EPYC), the env's step about 1% of it. More envs
# at the same train_freq would mean fewer updates per sample: another recipe, not a speed-up.
default: &default
  n_envs: 1
  normalize: false
  policy: MlpPolicy
  learning_rate: 1.0e-3
  buffer_size: 300000
  batch_size: 256
  learning_starts: 1000
  gamma: 0.98
  train_freq: 8
  gradient_steps: 8
  action_noise_std: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"
sp_gym/ArmMotor-v0: *default
sp_gym/Toy-v0: *default
sp_gym/PlantOptimizer-v0: *default
