# PPO defaults per env (rl-baselines3-zoo style). Actions are rescaled to [-1, 1].
sp_gym/ArmMotor-v0:
  # The recipe was chosen on 50 evaluation episodes per seed at eps = 0.005 from hanging with
  # 0.1 rad start noise (docs/training/seeds.csv; every candidate tried is listed in
  # benchmarks/results.md, 2026-12-17). 400k steps (sp-gym train's default --timesteps).
  # Runs are the same bit for bit on one machine, not across CPUs (torch's and numpy's kernels
  # differ in the last bits). Without train_eps_factors (below) seed 4's kept policy violated
  # in 4/50 episodes on an AMD EPYC host; intervention_penalty 2.0 fixed seed 4 and lost seed
  # 3; adding ent_coef 0.005, seed 4 violated in 2/50; adding violation_penalty 300 too, seeds
  # 1 and 4 did not learn (benchmarks/results.md, 2026-12-18, night)
  # 16 envs in one native vector env (--vec native): ~1900 steps/s alone on one core, where the
  # earlier 4 envs needed 1M steps (~20 min) for 3 of 4 seeds
  n_envs: 16
  normalize: true          # VecNormalize (observations and rewards); stats saved with the model
  policy: MlpPolicy
  n_steps: 128             # 16 x 128 = 2048 steps per update
  batch_size: 256
  n_epochs: 10
  learning_rate: 3.0e-4
  # 0.995 was tried (with and without the start mixture): seed 2 learned later (best at 375k
  # instead of 275k) and seed 1 still parked 11 degrees short of the target
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  # initial action std 1 (in [-1, 1] units): with 0.37 (log_std_init=-1) PPO found the swing-up
  # for 1 of 3 seeds in 1M steps
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=0.0)"
  # Reward shaping for the learner only (SafetyPenalty; evaluation reports the task reward):
  # without it PPO learns to lean on the filter at the joint limit, where the full model's
  # lagging currents make the filter oscillate across the boundary at eps = 0.005.
  intervention_penalty: 1.0  # per step on which the filter corrected the action
  violation_penalty: 100.0   # per step with info["cost"] > 0
  # the periodic evaluation every 25k steps (not sp-gym train's 100k): PPO's deterministic
  # policy here improves and collapses again within 50k steps (e.g. -221 then -2058 shaped
  # return), and best_model.zip is the evaluated policy that is kept
  eval_freq: 25000
  # the periodic evaluation's and sp-gym evaluate's env: the hanging start with 0.1 rad noise
  # (wide enough that the 50 evaluation episodes differ; 0.01 made them all alike)
  env_kwargs:
    init_noise: 0.1
  # each of the 16 training envs at its own eps, log-spaced from 0.4x to 4x --eps (0.002 to
  # 0.02 at the default 0.005; the evaluation stays at --eps): with every env at 0.005, seeds
  # 4 and 6 on the EPYC host kept policies that lean on the filter (intervention rates 0.78
  # and 0.99), and seed 4's violated in 4/50 episodes, the full model's current lag carrying
  # it across the boundary the reduced-order filter holds; envs with a larger lag penalise
  # leaning there. With the spread, seeds 0-4 and 6-8 there learn a safe swing-up
  # (intervention rates 0.11-0.21), seed 5 parks short of the target, seed 9's kept policy
  # violates (8 of 10, as without the spread, but seeds 0-4 all safe), and seed 0's policy is
  # safe at every eps from 0.001 to 0.035, where without the spread it violated at 0.01 and
  # 0.02 (benchmarks/results.md, 2026-12-24)
  train_eps_factors: [0.4, 4.0]
  # the training envs only (the task and its evaluation keep the keywords above):
  train_env_kwargs:
    # half of the episodes start anywhere in the safe swing, the other half near hanging:
    # only wide starts (init_noise [3.1, 1.3]) learned seed 2 but not seed 0; only hanging
    # starts (the earlier recipe) learned seeds 0, 1, 3 but not 2 in 1M steps
    wide_start_prob: 0.5
    wide_init_noise: [3.1, 1.3]
    # a 5x target bonus (task: 2): with the task's, the mixture parked short of the target on
    # seeds 1 and 3 (at q2 = -80 or q1 = 185 degrees, leaning on a joint limit)
    target_bonus: 10.0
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
