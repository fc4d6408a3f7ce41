# shellcheck shell=bash
# The paper's MuJoCo/Box2D PPO table: Gaussian PPO, DPPO (11 bins, alpha 1, beta 0) and DSPPO (alpha 0.5), 30 seeds,
# clean and N(0, 0.05^2) reward noise; per-env budgets and noisy betas of the implementation notes, section 5.
budget() { case "$1" in BipedalWalker|InvertedDoublePendulum) echo 1000000 ;; HumanoidStandup) echo 10000000 ;; *) echo 2000000 ;; esac; }
noisy_beta() { case "$1" in Ant|LunarLanderContinuous) echo 20 ;; Hopper|Swimmer) echo 50 ;; *) echo 25 ;; esac; }
for env in Ant BipedalWalker HalfCheetah Hopper HumanoidStandup InvertedDoublePendulum LunarLanderContinuous Swimmer Walker2d; do
  steps=$(budget "$env")
  for seed in $(seq 1 30); do for noise in 0 0.05; do
    beta=20; [ "$noise" != 0 ] && beta=$(noisy_beta "$env")
    job PPO sppo_continuous_discrete "$env" "$seed" "$noise" --actions gaussian --alpha 1 --beta 0 --total-timesteps "$steps"
    job DPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 1 --beta 0 --total-timesteps "$steps"
    job DSPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 0.5 --beta "$beta" --total-timesteps "$steps"
  done; done
done
