# PPO defaults per env (rl-baselines3-zoo style). Actions are rescaled to [-1, 1].
sp_gym/ArmMotor-v0:
  n_envs: 4
  normalize: true          # VecNormalize (observations and rewards); stats saved with the model
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  # initial action std 1 (in [-1, 1] units): with 0.37 (log_std_init=-1) PPO found the swing-up
  # for 1 of 3 seeds in 1M steps, with 1.0 for 3 of 4 (seeds 0, 2, 3; not 1)
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=0.0)"
  # Reward shaping for the learner only (SafetyPenalty; evaluation reports the task reward):
  # without it PPO learns to lean on the filter at the joint limit, where the full model's
  # lagging currents make the filter oscillate across the boundary at eps = 0.005.
  intervention_penalty: 1.0  # per step on which the filter corrected the action
  violation_penalty: 100.0   # per step with info["cost"] > 0
sp_gym/Toy-v0:
  n_envs: 4
  normalize: true
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.98
  gae_lambda: 0.95
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
sp_gym/PlantOptimizer-v0:
  n_envs: 4
  normalize: true
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.98
  gae_lambda: 0.95
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
