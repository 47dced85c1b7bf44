# How does the violation rate of a PPO nominal policy behind the reduced-order filter grow with
# eps, across seeds and filters, and against training without the filter?
#   sp-gym study run studies/arm_filters.yaml --out docs/studies/arm_filters
# 15 trials of 400k steps, the PPO recipe's length (it learns a safe swing-up on seeds 0-4 in
# 400k steps, docs/training/previous_recipe/seeds.csv): 5-7 min each on one core, so about 45 min with
# --max-concurrent 2 on a 2-core machine (docs/studies/ also holds a reduced run).
env: sp_gym/ArmMotor-v0
algo: ppo
seeds: [0, 1, 2, 3, 4]
train: {eps: 0.005, filter: [qp, half_sontag, none], timesteps: 400000}
eval: {eps_grid: "0.001:0.1:12", episodes: 50, filter: [qp, none]}
