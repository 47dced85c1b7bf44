"""Training and evaluation of nominal policies (stable-baselines3; the ``train`` extra).

- :mod:`sp_gym.training.train`: ``sp-gym train`` / ``python -m sp_gym.training.train``
  (``train/train.py`` in a checkout is the same command);
- :mod:`sp_gym.training.evaluate`: ``sp-gym evaluate`` / ``python -m sp_gym.training.evaluate``;
- :mod:`sp_gym.training.common`: hyperparameter files, run directories, seeding;
- :mod:`sp_gym.training.callbacks`: SB3 callbacks that log the safety statistics;
- ``hyperparams/{ppo,sac,td3}.yaml``: the default per-env hyperparameters, shipped with the
  package (:data:`sp_gym.training.common.HYPERPARAMS`).

Importing this package does not import stable-baselines3 or torch; the modules that train do.
"""
