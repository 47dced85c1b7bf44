# rl-zoo3 hyperparameters for TD3 through the reduced-order CBF filter:
#   python -m rl_zoo3.train --algo td3 --env sp_gym/ArmMotor-v0 --gym-packages sp_gym \
#       --conf-file "$(python -m sp_gym.training.zoo td3)"
# The algorithm's keywords are those of sp_gym/training/hyperparams/td3.yaml (sp-gym train);
# tests/test_zoo.py checks that they agree. See sp_gym/training/zoo/__init__.py.
sp_gym/ArmMotor-v0:
  n_timesteps: !!float 4e5
  n_envs: 1
  normalize: false
  env_kwargs:
    eps: 0.005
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
  learning_rate: 0.001
  buffer_size: 300000
  batch_size: 256
  learning_starts: 1000
  gamma: 0.98
  train_freq: 8
  gradient_steps: 8
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"
