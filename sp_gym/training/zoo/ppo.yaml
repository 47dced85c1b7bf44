# rl-zoo3 hyperparameters for PPO through the reduced-order CBF filter:
#   python -m rl_zoo3.train --algo ppo --env sp_gym/ArmMotor-v0 --gym-packages sp_gym \
#       --conf-file "$(python -m sp_gym.training.zoo ppo)"
# The algorithm's keywords are those of sp_gym/training/hyperparams/ppo.yaml (sp-gym train);
# tests/test_zoo.py checks that they agree. See sp_gym/training/zoo/__init__.py.
sp_gym/ArmMotor-v0:
  n_timesteps: !!float 4e5
  n_envs: 16
  normalize: true
  # sp-gym train's env_kwargs and train_env_kwargs together (rl-zoo3 has one set for training):
  # the start mixture and the training target bonus of the recipe (see hyperparams/ppo.yaml).
  # rl-zoo3's own evaluation env gets them too, unless --eval-env-kwargs replaces them; for
  # the task's (as sp-gym train evaluates), pass --eval-env-kwargs eps:0.005 init_noise:0.1
  # (sp-gym train's train_eps_factors, one eps per training env, has no rl-zoo3 counterpart:
  # rl-zoo3 builds every env with the same env_kwargs, so this file trains all at 0.005)
  env_kwargs:
    eps: 0.005
    init_noise: 0.1
    wide_start_prob: 0.5
    wide_init_noise: [3.1, 1.3]
    target_bonus: 10.0
  # the stack of sp-gym train, innermost first; outer_monitor (last) moves rl-zoo3's Monitor
  # outside it, so monitor.csv logs the safety/* keys of SafetyMonitor
  env_wrapper:
    - sp_gym.wrappers.CBFSafetyFilter:
        method: qp
    - sp_gym.wrappers.SafetyMonitor
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 1.0
    - sp_gym.wrappers.SafetyPenalty:
        intervention: 1.0
        violation: 100.0
    - sp_gym.training.zoo.outer_monitor
  callback:
    - sp_gym.training.callbacks.SafetyStatsCallback:
        print_freq: 5000
  policy: MlpPolicy
  n_steps: 128
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=0.0)"
sp_gym/Toy-v0:
  n_timesteps: !!float 1e5
  n_envs: 4
  normalize: true
  env_wrapper:
    - sp_gym.wrappers.CBFSafetyFilter:
        method: qp
    - sp_gym.wrappers.SafetyMonitor
    - gymnasium.wrappers.RescaleAction:
        min_action: -1.0
        max_action: 1.0
    - sp_gym.training.zoo.outer_monitor
  callback:
    - sp_gym.training.callbacks.SafetyStatsCallback:
        print_freq: 5000
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  gamma: 0.98
  gae_lambda: 0.95
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
