# shellcheck shell=bash
# The control arm: with Z = -1 the reverse PPO gradient equals the clipped-surrogate gradient, so SPPO(alpha, beta)
# takes the steps of PPO with actor coefficient alpha + beta * (-Z). "PPO_scaled" runs exactly that (beta 0), next
# to SPPO and PPO: what is left of SPPO's effect is the balance with the value/entropy terms and the grad-norm clip.
ATARI_GAMES="Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull
  MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball WizardOfWor"
for game in $ATARI_GAMES; do for seed in 1 2 3 4 5; do
  job PPO sppo_atari "$game" "$seed" 0 --alpha 1 --beta 0
  job SPPO sppo_atari "$game" "$seed" 0 --alpha 0.5 --beta 1.0
  job PPO_scaled sppo_atari "$game" "$seed" 0 --alpha 1.5 --beta 0
  job PPO sppo_atari "$game" "$seed" 0.1 --alpha 1 --beta 0
  job SPPO sppo_atari "$game" "$seed" 0.1 --alpha 0.5 --beta 10.0
  job PPO_scaled sppo_atari "$game" "$seed" 0.1 --alpha 10.5 --beta 0
done; done
for env in Hopper Walker2d; do for seed in $(seq 1 30); do
  job DPPO sppo_continuous_discrete "$env" "$seed" 0 --alpha 1 --beta 0
  job DSPPO sppo_continuous_discrete "$env" "$seed" 0 --alpha 0.5 --beta 20
  job DPPO_scaled sppo_continuous_discrete "$env" "$seed" 0 --alpha 20.5 --beta 0
done; done
