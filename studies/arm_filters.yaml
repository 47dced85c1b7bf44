# How does the violation rate of a PPO nominal policy behind the reduced-order filter grow with
# eps, across seeds and filters, and against training without the filter?
#   sp-gym study run studies/arm_filters.yaml --out docs/studies/arm_filters
# 15 trials of 400k steps, the PPO recipe's length (it learns a safe swing-up on seeds 0-4 in
# 400k steps, docs/training/previous_recipe/seeds.csv): 52 min 26 s with --max-concurrent 2 on a 2-core machine
# (5.6-7.7 min a trial; docs/studies/arm_filters/ holds the results, docs/studies/ a reduced run).
env: sp_gym/ArmMotor-v0
algo: ppo
seeds: [0, 1, 2, 3, 4]
# Every trial trains at exactly its train eps: the recipe's spread of the training envs' eps
# (train_eps_factors, added after this study's shipped run) is switched off
train: {eps: 0.005, filter: [qp, half_sontag, none], timesteps: 400000,
        hyperparams: {train_eps_factors: null}}
eval: {eps_grid: "0.001:0.1:12", episodes: 50, filter: [qp, none]}
