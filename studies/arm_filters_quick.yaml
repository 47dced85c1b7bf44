# A reduced studies/arm_filters.yaml that fits in about 20 minutes on a shared 2-core machine:
# 2 seeds (not 5), 50k training steps (not 1M), a 6-point eval grid with 10 episodes per eps
# (not 12 x 50). Its policies are far from trained: it shows the study machinery, not results.
#   sp-gym study run studies/arm_filters_quick.yaml --out docs/studies/arm_filters_quick
env: sp_gym/ArmMotor-v0
algo: ppo
seeds: [0, 1]
train:
  eps: 0.005
  filter: [qp, half_sontag, none]
  timesteps: 50000
  checkpoint_freq: 10000
  eval_freq: 25000
  eval_episodes: 2
  hyperparams: {train_eps_factors: null}  # train at exactly train.eps (as arm_filters.yaml)
eval: {eps_grid: "0.001:0.1:6", episodes: 10, filter: [qp, none]}
