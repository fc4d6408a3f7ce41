# shellcheck shell=bash
# Where SPPO's gain comes from: the gap SPPO - PPO_authors in three steps (benchmark/report.py --attribution):
#   advantage normalisation  PPO - PPO_authors       (the authors' Atari PPO ran without it, their SPPO with it)
#   actor-loss scale         PPO_scaled - PPO        (at Z = -1 SPPO steps like PPO with actor coefficient alpha + beta)
#   the rest                 SPPO - PPO_scaled       (the balance with the value/entropy terms, the grad-norm clip)
# Atari: the 22 games, clean (beta 1) and BSC(0.1) (beta 10), 5 seeds. Continuous: DPPO, DPPO_scaled and DSPPO on the
# 9 environments with the continuous_ppo preset's budgets and betas, 30 seeds; the authors' DPPO normalised its
# advantages as DSPPO does, so the first step is zero there by construction.
ATARI_GAMES="Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull
  MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball WizardOfWor"
for game in $ATARI_GAMES; do for seed in 1 2 3 4 5; do for noise in 0 0.1; do
  beta=1.0 scaled=1.5; [ "$noise" != 0 ] && beta=10.0 scaled=10.5   # scaled: alpha + beta * (-Z), Z = -1
  job PPO_authors sppo_atari "$game" "$seed" "$noise" --alpha 1 --beta 0 --no-norm-adv
  job PPO sppo_atari "$game" "$seed" "$noise" --alpha 1 --beta 0
  job PPO_scaled sppo_atari "$game" "$seed" "$noise" --alpha "$scaled" --beta 0
  job SPPO sppo_atari "$game" "$seed" "$noise" --alpha 0.5 --beta "$beta"
done; done; done
budget() { case "$1" in BipedalWalker|InvertedDoublePendulum) echo 1000000 ;; HumanoidStandup) echo 10000000 ;; *) echo 2000000 ;; esac; }
noisy_beta() { case "$1" in Ant|LunarLanderContinuous) echo 20 ;; Hopper|Swimmer) echo 50 ;; *) echo 25 ;; esac; }
for env in Ant BipedalWalker HalfCheetah Hopper HumanoidStandup InvertedDoublePendulum LunarLanderContinuous Swimmer Walker2d; do
  steps=$(budget "$env")
  for seed in $(seq 1 30); do for noise in 0 0.05; do
    beta=20; [ "$noise" != 0 ] && beta=$(noisy_beta "$env")   # an integer: DPPO_scaled's alpha is 0.5 + beta
    job DPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 1 --beta 0 --total-timesteps "$steps"
    job DPPO_scaled sppo_continuous_discrete "$env" "$seed" "$noise" --alpha "$beta.5" --beta 0 --total-timesteps "$steps"
    job DSPPO sppo_continuous_discrete "$env" "$seed" "$noise" --alpha 0.5 --beta "$beta" --total-timesteps "$steps"
  done; done
done
