# shellcheck shell=bash
# The paper's Atari A2C vs SA2C table: 22 games x 5 seeds; alpha 0.5; beta 5.0 clean; under BSC(0.1) beta 1.0 for
# the games below and 5.0 for the rest (implementation notes, section 5).
ATARI_GAMES="Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull
  MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball WizardOfWor"
NOISY_BETA_1=" Alien Assault Gravitar MsPacman Qbert StarGunner TimePilot UpNDown VideoPinball "
for game in $ATARI_GAMES; do for seed in 1 2 3 4 5; do
  noisy_beta=5.0; [[ "$NOISY_BETA_1" == *" $game "* ]] && noisy_beta=1.0
  job A2C sa2c_atari "$game" "$seed" 0 --alpha 1 --beta 0
  job SA2C sa2c_atari "$game" "$seed" 0 --alpha 0.5 --beta 5.0
  job A2C sa2c_atari "$game" "$seed" 0.1 --alpha 1 --beta 0
  job SA2C sa2c_atari "$game" "$seed" 0.1 --alpha 0.5 --beta "$noisy_beta"
done; done
