# shellcheck shell=bash
# About 5 minutes on 2 idle cores (9 min of CPU): DPPO vs DSPPO on InvertedDoublePendulum (50k steps, an evaluation every 10k) and
# PPO vs SPPO on Breakout (20k steps), 2 seeds each: 8 jobs that exercise the whole path into a report.
for seed in 1 2; do
  job DPPO sppo_continuous_discrete InvertedDoublePendulum "$seed" 0 --alpha 1 --beta 0 --total-timesteps 50000 --eval-every 10000 --eval-episodes 5
  job DSPPO sppo_continuous_discrete InvertedDoublePendulum "$seed" 0 --alpha 0.5 --beta 20 --total-timesteps 50000 --eval-every 10000 --eval-episodes 5
  job PPO sppo_atari Breakout "$seed" 0 --alpha 1 --beta 0 --total-timesteps 20480
  job SPPO sppo_atari Breakout "$seed" 0 --alpha 0.5 --beta 1.0 --total-timesteps 20480
done
