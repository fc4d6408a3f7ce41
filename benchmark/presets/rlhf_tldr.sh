# shellcheck shell=bash
# The paper's TL;DR summarisation comparisons, 4 seeds each ("We use 4 different random seeds for each task"):
#   GPT-J (its RLHF table, TL;DR columns): PPO vs SPPO (alpha 0.5, beta 0.2): 8 jobs;
#   Qwen2-0.5B (its Qwen figure): PPO vs SPPO with beta 0.2 and with beta 20 (alpha 0.5): 12 jobs. 20 in all.
# The paper's data and policy from the hub: --dataset CarperAI/openai_summarize_tldr (the filtered Reddit TL;DR
# of Stiennon et al.; the validation and test documents are cut from its train split by --split-seed, a choice of
# this script), --policy CarperAI/openai_summarize_tldr_sft (the paper's GPT-J SFT model) with --sft-steps 0 (it is
# already supervised), a LoRA adapter (r 8, alpha 64, dropout 0.1: the scripts' default). Schedule: the scripts'
# default, the paper's table: 100 updates x 64 trajectories, minibatch 32, 4 epochs, AdamW lr 5e-6 (wd 0.01), gamma
# 1, GAE lambda 0.95, clip 0.2, KL 0.002, prompts <= 500 tokens, summaries <= 50 tokens; PPO normalises advantages.
# The reward model: the paper's is TRIL's GPT-J with LoRA adapters trained on Stiennon et al.'s comparisons, not a
# single-score hub model these scripts can load. Chosen here: OpenAssistant/reward-model-deberta-v3-large-v2 (a
# single-score DeBERTa-v3 reward model trained partly on the same summarize_from_feedback comparisons), read with
# --rm-max-len 512 (its window). Set TLDR_RM=<hub id or folder> to use another. Scores on another reward model are
# not on the paper's scale (its PPO 5.94 +- 0.08, SPPO 6.13 +- 0.02; win rate 43.25 vs 52.50 %, by GPT-4 Turbo).
# The judge: add `-- --judge-url https://api.openai.com/v1` (OPENAI_API_KEY in the environment; --judge-model is
# the paper's gpt-4-turbo-2024-04-09 by default) for test/judge_win_rate; without it report.py has the reward
# model's win rate against the reference summaries (test/rm_win_rate) and ROUGE-L.
# Qwen2-0.5B: --policy Qwen/Qwen2-0.5B with a LoRA adapter, "the same reward model and hyperparameters" (paper).
# The paper is silent on its warm start and its length: chosen here, --sft-steps 0 (the base model as it is, as the
# paper names no SFT model for it; --sft-steps 200 would warm-start it on the train summaries) and --num-updates
# 1000 (its figure shows SPPO beta 20 dropping after 300 epochs and PPO around epoch 900), evaluated every 25.
# Not in the paper, chosen here: seeds 1-4; --cuda (bf16 autocast; the paper used one A100 80GB).
# Needs the hub (HF_HUB_OFFLINE unset) and a GPU. Then: python benchmark/report.py sweeps/rlhf_tldr
TLDR_RM="${TLDR_RM:-OpenAssistant/reward-model-deberta-v3-large-v2}"
TLDR_HUB=(--dataset CarperAI/openai_summarize_tldr --reward-model "$TLDR_RM" --rm-max-len 512 --sft-steps 0 --cuda)
GPTJ=(--policy CarperAI/openai_summarize_tldr_sft)
QWEN=(--policy Qwen/Qwen2-0.5B --num-updates 1000 --eval-every 25)
for seed in 1 2 3 4; do
  rlhf_job PPO sppo_rlhf_tldr tldr_gptj "$seed" "${TLDR_HUB[@]}" "${GPTJ[@]}" --alpha 1 --beta 0
  rlhf_job SPPO sppo_rlhf_tldr tldr_gptj "$seed" "${TLDR_HUB[@]}" "${GPTJ[@]}" --alpha 0.5 --beta 0.2
  rlhf_job PPO sppo_rlhf_tldr tldr_qwen2 "$seed" "${TLDR_HUB[@]}" "${QWEN[@]}" --alpha 1 --beta 0
  rlhf_job SPPO sppo_rlhf_tldr tldr_qwen2 "$seed" "${TLDR_HUB[@]}" "${QWEN[@]}" --alpha 0.5 --beta 0.2
  rlhf_job SPPO_b20 sppo_rlhf_tldr tldr_qwen2 "$seed" "${TLDR_HUB[@]}" "${QWEN[@]}" --alpha 0.5 --beta 20
done
# shellcheck disable=SC2034  # read by benchmark/run.sh, which sources this file
PRESET_GPUS=1  # with --slurm, one GPU per task (--gres=gpu:1) unless --gpus says otherwise
