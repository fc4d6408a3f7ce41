# shellcheck shell=bash
# The paper's appendix table "On and Off Advantage Normalization": PPO with and without per-minibatch advantage
# normalisation on IMDB and on TL;DR, 4 seeds each ("over 4 different random seeds"): 16 jobs. The paper's numbers
# (reward-model score, mean +- s.e.): IMDB 0.77 +- 0.01 without -> 0.89 +- 0.02 with; TL;DR 6.06 +- 0.02 without
# -> 5.94 +- 0.08 with (it kept normalisation, for PPO and SPPO, because IMDB gains more than TL;DR loses).
# The settings are those of rlhf_imdb.sh (GPT-2, lvwerra/distilbert-imdb, hub IMDB) and of rlhf_tldr.sh's GPT-J
# arm (CarperAI/openai_summarize_tldr_sft on CarperAI/openai_summarize_tldr, the reward model TLDR_RM, by default
# OpenAssistant/reward-model-deberta-v3-large-v2: the paper's TRIL GPT-J reward model is not on the hub in a form
# these scripts load; see rlhf_tldr.sh), with the scripts' default schedules (the paper's table). The normalised
# arm (PPO) is the same run as those presets' PPO jobs (same flags and seeds): copy their run folders into
# sweeps/rlhf_adv_norm/jobs/ instead of rerunning them if you have them (run.sh skips a job whose folder has DONE).
# Not in the paper, chosen here: seeds 1-4; --cuda. Needs the hub and a GPU.
# Then: python benchmark/report.py sweeps/rlhf_adv_norm
TLDR_RM="${TLDR_RM:-OpenAssistant/reward-model-deberta-v3-large-v2}"
IMDB_HUB=(--policy gpt2 --reward-model lvwerra/distilbert-imdb --dataset imdb --cuda)
TLDR_HUB=(--dataset CarperAI/openai_summarize_tldr --reward-model "$TLDR_RM" --rm-max-len 512 --sft-steps 0 --cuda
  --policy CarperAI/openai_summarize_tldr_sft)
for seed in 1 2 3 4; do
  rlhf_job PPO sppo_rlhf_imdb imdb_gpt2 "$seed" "${IMDB_HUB[@]}" --alpha 1 --beta 0
  rlhf_job PPO_no_norm_adv sppo_rlhf_imdb imdb_gpt2 "$seed" "${IMDB_HUB[@]}" --alpha 1 --beta 0 --no-norm-adv
  rlhf_job PPO sppo_rlhf_tldr tldr_gptj "$seed" "${TLDR_HUB[@]}" --alpha 1 --beta 0
  rlhf_job PPO_no_norm_adv sppo_rlhf_tldr tldr_gptj "$seed" "${TLDR_HUB[@]}" --alpha 1 --beta 0 --no-norm-adv
done
# shellcheck disable=SC2034  # read by benchmark/run.sh, which sources this file
PRESET_GPUS=1  # with --slurm, one GPU per task (--gres=gpu:1) unless --gpus says otherwise
