# shellcheck shell=bash
# The paper's IMDB positive-sentiment comparison (its RLHF table, IMDB columns): PPO vs SPPO (alpha 0.5, beta 0.4),
# 4 seeds each ("We use 4 different random seeds for each task"): 8 jobs. The paper's models and data, from the hub:
#   --policy gpt2 (GPT-2, 124M, the paper's base policy), --reward-model lvwerra/distilbert-imdb (the DistilBERT
#   sentiment classifier TRIL uses; its positive-class probability is the reward), --dataset imdb (the hub's IMDB
#   train reviews: prompts are their first halves, <= 64 tokens; the validation prompts and reviews are cut from
#   the same split by --split-seed, a choice of this script: TRIL evaluates on its own split).
# The schedule is the scripts' default, the paper's hyperparameter table: 60 updates x 112 trajectories, minibatch
# 28, 5 epochs, AdamW lr 5e-6, gamma 0.99, GAE lambda 0.95, clip 0.2, KL 0.001, 48 generated tokens (top-k 50), and
# advantage normalisation for PPO as for SPPO (the paper added it to TRIL's PPO; rlhf_adv_norm.sh turns it off).
# Paper's result (4 seeds, mean +- s.e.): reward 0.54 (SFT) -> PPO 0.89 +- 0.02, SPPO 0.92 +- 0.01; perplexity
# 33.02 -> 41.09 +- 0.43 (PPO), 40.60 +- 0.44 (SPPO) (report.py: eval/reward and eval/review_perplexity).
# Not in the paper, chosen here: seeds 1-4; --cuda (bf16 autocast where the GPU supports it; the paper used one
# A100 80GB); evaluation on the scripts' default 100 validation prompts every 10 updates.
# Needs the hub (HF_HUB_OFFLINE unset) and a GPU. Then: python benchmark/report.py sweeps/rlhf_imdb
IMDB_HUB=(--policy gpt2 --reward-model lvwerra/distilbert-imdb --dataset imdb --cuda)
for seed in 1 2 3 4; do
  rlhf_job PPO sppo_rlhf_imdb imdb_gpt2 "$seed" "${IMDB_HUB[@]}" --alpha 1 --beta 0
  rlhf_job SPPO sppo_rlhf_imdb imdb_gpt2 "$seed" "${IMDB_HUB[@]}" --alpha 0.5 --beta 0.4
done
# shellcheck disable=SC2034  # read by benchmark/run.sh, which sources this file
PRESET_GPUS=1  # with --slurm, one GPU per task (--gres=gpu:1) unless --gpus says otherwise
