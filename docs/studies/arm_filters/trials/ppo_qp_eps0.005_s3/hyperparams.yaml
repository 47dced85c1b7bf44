sp_gym/ArmMotor-v0:
  n_envs: 16
  normalize: true
  policy: MlpPolicy
  n_steps: 128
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
  eval_freq: 25000
  env_kwargs:
    init_noise: 0.1
  train_env_kwargs:
    wide_start_prob: 0.5
    wide_init_noise:
    - 3.1
    - 1.3
    target_bonus: 10.0
