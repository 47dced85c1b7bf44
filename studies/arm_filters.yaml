# How does the violation rate of a PPO nominal policy behind the reduced-order filter grow with
# eps, across seeds and filters, and against training without the filter?
#   sp-gym study run studies/arm_filters.yaml --out docs/studies/arm_filters
# 15 trials of 1M steps (hours on one machine; see docs/studies/ for a reduced run).
env: sp_gym/ArmMotor-v0
algo: ppo
seeds: [0, 1, 2, 3, 4]
train: {eps: 0.005, filter: [qp, half_sontag, none], timesteps: 1000000}
eval: {eps_grid: "0.001:0.1:12", episodes: 50, filter: [qp, none]}
