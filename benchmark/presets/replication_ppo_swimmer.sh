# shellcheck shell=bash
# The pre-registered replication of docs/replication_ppo.md: the paper's table ppo_noise_result, Swimmer, DPPO
# (alpha 1, beta 0) against DSPPO (alpha 0.5, beta 50) under N(0, 0.05^2) reward noise, seeds 1-30, 2M steps, with
# the control arm DPPO_scaled (alpha 50.5 = DSPPO's alpha + beta, beta 0: at Z = -1 the steps DSPPO takes). The three
# arms run seed by seed (DPPO, DSPPO, DPPO_scaled for each seed), so an interrupted sweep leaves them balanced. Run it
# from a git worktree of a fixed commit with --results pointing at the checkout's docs/results/replication_ppo:
#   bash benchmark/run.sh --preset replication_ppo_swimmer --workers 2 --sweep-dir ../replication-ppo-sweep \
#       --results "$CHECKOUT/docs/results/replication_ppo"
# Every setting is written out, not left to the script's defaults: SB3's PPO defaults, which the authors' runs used
# (their hyperparams/sppo.yml sets only normalize: true for Swimmer-v4; their run_continuous_srl.sh sets
# normalize_advantage=True for sppo), with 11 bins and Z = -1. Evaluations every 200k steps (9 and a final one at the
# end of the run) do not change what is learned.
common=(--total-timesteps 2000000 --actions discrete --bins 11 --learning-rate 0.0003 --no-anneal-lr --num-envs 1
  --num-steps 2048 --num-minibatches 32 --update-epochs 10 --gamma 0.99 --gae-lambda 0.95 --norm-adv --clip-coef 0.2
  --no-clip-vloss --ent-coef 0.0 --vf-coef 0.5 --max-grad-norm 0.5 --norm-obs --norm-reward --clip-obs 10.0
  --clip-reward 10.0 --z -1.0 --eval-every 200000 --eval-episodes 10)
for seed in $(seq 1 30); do
  job DPPO sppo_continuous_discrete Swimmer "$seed" 0.05 --alpha 1 --beta 0 "${common[@]}"
  job DSPPO sppo_continuous_discrete Swimmer "$seed" 0.05 --alpha 0.5 --beta 50 "${common[@]}"
  job DPPO_scaled sppo_continuous_discrete Swimmer "$seed" 0.05 --alpha 50.5 --beta 0 "${common[@]}"
done
