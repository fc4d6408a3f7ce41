# shellcheck shell=bash
# The paper's beta-sensitivity table: SPPO with alpha 0.5 and beta in {0.5, 1, 5, 10, 25} against PPO, on the 22
# Atari games, clean and under BSC(0.1), 5 seeds. Report with: benchmark/report.py SWEEP --baseline PPO
ATARI_GAMES="Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull
  MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball WizardOfWor"
for game in $ATARI_GAMES; do for seed in 1 2 3 4 5; do for noise in 0 0.1; do
  job PPO sppo_atari "$game" "$seed" "$noise" --alpha 1 --beta 0
  for beta in 0.5 1 5 10 25; do
    job "SPPO_b$beta" sppo_atari "$game" "$seed" "$noise" --alpha 0.5 --beta "$beta"
  done
done; done; done
