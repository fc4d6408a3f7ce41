# shellcheck shell=bash
# PPO vs SPPO on both RLHF tasks with the offline defaults (SmolLM2-135M, the MiniLM reward models, the packaged
# IMDB reviews and BBC News articles; no hub), sized for 2 CPU cores: 2 seeds x 2 arms x 2 tasks = 8 jobs, 2 at a
# time with 1 thread each, about 1 hour (measured below), after a one-time build of the cached models (the two
# `prepare` steps, --prepare-only with the jobs' cache-relevant flags, run by run.sh before the jobs with every
# core: about 21 min on 2 idle cores, docs/rlhf.md: the IMDB reward model 11.3 min, the TL;DR warm start and
# reward model 9.8 min; a second run of the preset, or the docs' CPU-sized runs, reuse them).
#   IMDB:  SPPO (alpha 0.5, beta 0.4) vs PPO; docs/rlhf.md's CPU-sized run (16 trajectories, minibatch 8, 4 epochs,
#          32 + 24 tokens, lr 3e-5) cut to 10 updates, evaluated at updates 0, 5, 10 on 32 prompts / 16 reviews.
#   TL;DR: SPPO (alpha 0.5, beta 0.2) vs PPO; docs/rlhf.md's CPU-sized run (96-token prompts, 20-token summaries,
#          a 60-step warm start, lr 1e-4) cut to 6 updates of 2 epochs, evaluated at 0, 3, 6 on 32 validation
#          documents and, at 0 and 6, 48 test documents.
# Measured (2026-12-16, 1 thread, with a benchmark study's 2 jobs on the same 2 cores, so each run had about 2/3
# of a core; the timing models had the offline reward models' architecture, untrained): IMDB 61-64 s per update
# (87 s the first), an evaluation of 64 prompts + 32 reviews 61-96 s, a 1.6 GB checkpoint 14 s; TL;DR 145 s per
# update (16 trajectories, 4 epochs: rollout 28 s, update 117 s; 348 s for the next, with a test suite also
# running), evaluation 2.0-2.4 s per document (64 validation 151 s, 200 test 375 s). Hence, estimated per job:
# IMDB about 14 min (10 x 64 s, 3 evaluations at half that size, 2 checkpoints), TL;DR about 16 min (~88 s per
# update at 2 epochs x 6, 3 validation and 2 test evaluations): ~60 min for the 8 jobs on 2 cores at the loaded
# speeds, less on idle cores. An estimate from those pieces: the preset has not been run end to end at this size
# (tests/test_rlhf_sweep.py runs it on tiny models). Disk: each IMDB job keeps a 1.6 GB checkpoint.
# A check of the pipeline and of the direction of the effect on two seeds, not a result with statistical power.
# IMDB_EXTRA / TLDR_EXTRA: more flags for the IMDB / TL;DR jobs and their prepare step (e.g. --cache-dir DIR;
# tests/test_rlhf_sweep.py gives tiny models this way); they come last, so they override the flags above.
# Then: python benchmark/report.py sweeps/rlhf_cpu
# shellcheck disable=SC2206  # IMDB_EXTRA / TLDR_EXTRA are word-split on purpose
IMDB_CPU=(--trajectories-per-update 16 --minibatch-size 8 --update-epochs 4 --prompt-len 32 --gen-len 24
  --learning-rate 3e-5 --num-updates 10 --eval-every 5 --eval-prompts 32 --eval-ppl-reviews 16 --eval-batch-size 16
  --checkpoint-every 5 ${IMDB_EXTRA:-})
TLDR_CPU=(--trajectories-per-update 16 --minibatch-size 8 --update-epochs 2 --prompt-len 96 --gen-len 20
  --sft-steps 60 --learning-rate 1e-4 --num-updates 6 --eval-every 3 --eval-prompts 32 --test-prompts 48
  --eval-batch-size 16 --checkpoint-every 3 ${TLDR_EXTRA:-})
prepare sppo_rlhf_imdb "${IMDB_CPU[@]}"
prepare sppo_rlhf_tldr "${TLDR_CPU[@]}"
for seed in 1 2; do
  rlhf_job PPO sppo_rlhf_imdb imdb "$seed" "${IMDB_CPU[@]}" --alpha 1 --beta 0
  rlhf_job SPPO sppo_rlhf_imdb imdb "$seed" "${IMDB_CPU[@]}" --alpha 0.5 --beta 0.4
  rlhf_job PPO sppo_rlhf_tldr tldr "$seed" "${TLDR_CPU[@]}" --alpha 1 --beta 0
  rlhf_job SPPO sppo_rlhf_tldr tldr "$seed" "${TLDR_CPU[@]}" --alpha 0.5 --beta 0.2
done
