sp_gym/ArmMotor-v0:
  n_envs: 4
  normalize: true
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: dict(net_arch=[64, 64], log_std_init=0.0)
  intervention_penalty: 1.0
  violation_penalty: 100.0
