# shellcheck shell=bash
# The paper's Atari PPO vs SPPO table: 22 games x 5 seeds; beta 1.0 clean, beta 10.0 under BSC(0.1); alpha 0.5.
# 10M steps per run (rl-zoo3's budget; the authors' scripts ran 5M: add `-- --total-timesteps 5000000`).
# PPO_authors is PPO as the authors' run_discrete_*.sh ran it: without advantage normalisation (they set
# normalize_advantage=True for sppo only); PPO normalises per minibatch as SPPO does (docs/benchmark.md).
ATARI_GAMES="Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull
  MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball WizardOfWor"
for game in $ATARI_GAMES; do for seed in 1 2 3 4 5; do
  job PPO_authors sppo_atari "$game" "$seed" 0 --alpha 1 --beta 0 --no-norm-adv
  job PPO sppo_atari "$game" "$seed" 0 --alpha 1 --beta 0
  job SPPO sppo_atari "$game" "$seed" 0 --alpha 0.5 --beta 1.0
  job PPO_authors sppo_atari "$game" "$seed" 0.1 --alpha 1 --beta 0 --no-norm-adv
  job PPO sppo_atari "$game" "$seed" 0.1 --alpha 1 --beta 0
  job SPPO sppo_atari "$game" "$seed" 0.1 --alpha 0.5 --beta 10.0
done; done
