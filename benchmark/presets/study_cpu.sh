# shellcheck shell=bash
# A study this 2-core machine can run (docs/results.md): the attribution preset cut to 2 continuous environments and
# one Atari game. Sized from measured steps/s (2 jobs at once, 1 thread each, 2026-12-16): Hopper DPPO 1,385,
# LunarLanderContinuous DPPO 1,806, Breakout SPPO 274 -> about 75 min of continuous jobs + 70 min of Breakout on
# 2 cores (~2.4 h with evaluations; resumable: rerun the same command after a stop).
#   continuous: Hopper and LunarLanderContinuous, clean and N(0, 0.05^2) reward noise; DPPO, DSPPO (the paper's beta:
#               20 clean; 50 Hopper, 20 LunarLander noisy) and DPPO_scaled (alpha 0.5 + beta); 5 seeds, 200k steps,
#               scored by the last of 4 evaluations of 10 episodes
#   Atari:      Breakout under BSC(0.1): PPO_authors, PPO, PPO_scaled, SPPO (beta 10); 3 seeds, 200k steps, scored
#               by the mean of the last 10 training games. Breakout rather than Pong: PPO's Breakout score moves
#               within 200k steps, Pong's stays at -21 for far longer.
# Then: python benchmark/report.py sweeps/study_cpu --attribution
noisy_beta() { case "$1" in Hopper) echo 50 ;; *) echo 20 ;; esac; }
for seed in 1 2 3; do
  job PPO_authors sppo_atari Breakout "$seed" 0.1 --alpha 1 --beta 0 --no-norm-adv --total-timesteps 200704 --env-threads 1
  job PPO sppo_atari Breakout "$seed" 0.1 --alpha 1 --beta 0 --total-timesteps 200704 --env-threads 1
  job PPO_scaled sppo_atari Breakout "$seed" 0.1 --alpha 10.5 --beta 0 --total-timesteps 200704 --env-threads 1
  job SPPO sppo_atari Breakout "$seed" 0.1 --alpha 0.5 --beta 10.0 --total-timesteps 200704 --env-threads 1
done
for env in Hopper LunarLanderContinuous; do for seed in 1 2 3 4 5; do for noise in 0 0.05; do
  beta=20; [ "$noise" != 0 ] && beta=$(noisy_beta "$env")
  common=(--total-timesteps 200704 --eval-every 50176 --eval-episodes 10)
  job DPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 1 --beta 0 "${common[@]}"
  job DPPO_scaled sppo_continuous_discrete "$env" "$seed" "$noise" --alpha "$beta.5" --beta 0 "${common[@]}"
  job DSPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 0.5 --beta "$beta" "${common[@]}"
done; done; done
