# shellcheck shell=bash
# The pre-registered replication of docs/replication.md: the paper's table a2c_noise_result, LunarLanderContinuous,
# DA2C (alpha 1, beta 0) against DSA2C (alpha 0.5, beta 5) under N(0, 0.05^2) reward noise, seeds 1-30, 2M steps.
# The 60 primary jobs come first, seed by seed (an interrupted sweep leaves the arms balanced), then the optional
# DA2C_scaled arm (alpha 5.5 = DSA2C's alpha + beta, beta 0). Run it from a git worktree of a fixed commit with
# --results pointing at the checkout's docs/results/replication (see docs/replication.md):
#   bash benchmark/run.sh --preset replication_a2c_lunar --workers 2 --sweep-dir ../replication-sweep \
#       --results "$CHECKOUT/docs/results/replication"
# --optimizer torch-rmsprop: SB3's A2C default, which the authors' MuJoCo/Box2D runs used (hyperparams/ra2c.yml sets
# none). Evaluations every 200k steps (10 and a final one) do not change what is learned.
common=(--total-timesteps 2000000 --optimizer torch-rmsprop --eval-every 200000 --eval-episodes 10)
for seed in $(seq 1 30); do
  job DA2C sa2c_continuous_discrete LunarLanderContinuous "$seed" 0.05 --alpha 1 --beta 0 "${common[@]}"
  job DSA2C sa2c_continuous_discrete LunarLanderContinuous "$seed" 0.05 --alpha 0.5 --beta 5 "${common[@]}"
done
for seed in $(seq 1 30); do
  job DA2C_scaled sa2c_continuous_discrete LunarLanderContinuous "$seed" 0.05 --alpha 5.5 --beta 0 "${common[@]}"
done
