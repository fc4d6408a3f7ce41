"""What every script of this project shares and that is not the algorithm: the run harness, written once and tested
once (tests/test_symrl_utils.py; the RLHF modules in tests/test_rlhf_run.py, test_rlhf_tasks.py and
test_rlhf_tldr_math.py), as CleanRL keeps `cleanrl_utils/`.

Each script keeps its algorithm inline and in CleanRL's order: `Args`, the environment pipeline, the network, the
rollout storage, advantage normalisation, the losses and the training loop. What lives here is the same in every
script and changes nothing that is learned:

  cli.py     the command line's one-line failures: tyro's errors condensed, `--resume` read and checked, flags a
             resume may not change, finite floats, names that are plain folder names, each flag's range
  run.py     the run directory: its writer lock, a default name unique below the second, checksummed atomic
             checkpoints, SIGINT/SIGTERM as a request to stop at the next update, the non-finite check, exit codes
  media.py   `--capture-video`'s recorder, `--track`'s W&B start-up, the saved model and `--eval-only`'s log
  atari.py   the Atari scripts' wrappers (SB3's AtariWrapper, every state restorable) and the ale-vector backend
  continuous.py  the continuous scripts' env helpers: the paper's ids, VecNormalize's normaliser, MuJoCo's warnings
  rlhf_run.py  the RLHF scripts' run harness: the process group (one process or accelerate's), the run directory
             and its lock, the evaluation/checkpoint/pause schedule, the checkpoint and its restore, the logs, the
             loop's guard (a failed write in one line; the writer, W&B and the lock closed however it ends) and the
             non-finite stop
  rlhf_assets.py  the RLHF scripts' offline assets (the offline policy, TL;DR's SFT warm start, the two offline
             reward models) cached by recipe and published atomically, and the HTTP client of TL;DR's LLM judge
  rlhf_tasks.py  the RLHF tasks' dataset readers (offline corpora, local files, hub datasets) and TL;DR's text
             metrics (ROUGE-L, win rates)
"""
