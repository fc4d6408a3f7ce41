# shellcheck shell=bash
# The paper's MuJoCo/Box2D A2C table: Gaussian A2C, DA2C and DSA2C (alpha 0.5), 30 seeds, 2M steps, clean and
# N(0, 0.05^2) reward noise; the per-env betas of the implementation notes, section 5 (Swimmer: gamma 0.9999).
# --optimizer torch-rmsprop: SB3's A2C default, which the authors' MuJoCo/Box2D runs used (their hyperparams/ra2c.yml
# names no optimiser there); the script's default is the TensorFlow-style RMSprop rl-zoo3 uses on Atari.
clean_beta() { case "$1" in BipedalWalker|HumanoidStandup) echo 0.5 ;; HalfCheetah|InvertedDoublePendulum|LunarLanderContinuous) echo 5.0 ;; *) echo 0.2 ;; esac; }
noisy_beta() { case "$1" in Ant) echo 0.2 ;; LunarLanderContinuous) echo 5.0 ;; *) echo 10.0 ;; esac; }
for env in Ant BipedalWalker HalfCheetah Hopper HumanoidStandup InvertedDoublePendulum LunarLanderContinuous Swimmer Walker2d; do
  extra=(--optimizer torch-rmsprop); [ "$env" = Swimmer ] && extra+=(--gamma 0.9999)
  for seed in $(seq 1 30); do for noise in 0 0.05; do
    beta=$(clean_beta "$env"); [ "$noise" != 0 ] && beta=$(noisy_beta "$env")
    job A2C sa2c_continuous_discrete "$env" "$seed" "$noise" --actions gaussian --alpha 1 --beta 0 "${extra[@]}"
    job DA2C sa2c_continuous_discrete "$env" "$seed" "$noise" --alpha 1 --beta 0 "${extra[@]}"
    job DSA2C sa2c_continuous_discrete "$env" "$seed" "$noise" --alpha 0.5 --beta "$beta" "${extra[@]}"
  done; done
done
