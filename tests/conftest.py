import gc
import os
import sys

import pytest

# One thread per process, in every test and every script a test starts (they inherit the environment): `-n 2` runs
# two workers on two cores, and OpenMP's default of one thread per core would put four spinning threads there.
# Oversubscribed, a small matmul waits on the other threads' spin: tiny-network tests ran 30x slower (9 s for
# 0.3 s). The scripts' own thread use is tested where it matters (the env threads, the DDP check).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
# No test reaches the network: the hub's offline mode is read when huggingface_hub is first imported, so it is set
# here, before any test module imports a script (tests that start a script pass it on through the environment).
os.environ["HF_HUB_OFFLINE"] = "1"

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


# The longest tests (35-115 s each with `-n 1` beside the authors' sweep, 2026-12-23), first in the order below. Under
# `--dist loadgroup` (pytest.ini) xdist hands out the groups first, largest first (ONE_WORKER and SHARED_STATE below),
# then the tests in no group in this order: the six of these in no group start before the short ones, so that `-n 2`
# does not end on one of them with the other worker idle. The other two (the GGUF conversion and the two-process
# launch) are in test_rlhf_imdb_run.py's group, which they open. A renamed test only loses its place in the queue.
LONG_FIRST = (
    "test_slurm_array_finishes_through_grace_signals_and_requeues_exactly",
    "test_evaluating_once_at_the_end_leaves_their_training_unchanged",  # where the authors' venv is built
    "test_rlhf_cpu_preset_on_tiny_models_through_run_sh_into_a_report",
    "test_the_offline_policy_conversion_keeps_the_logits",
    "test_a_search_killed_with_sigkill_resumes_with_no_trial_counted_twice",
    "test_two_process_accelerate_launch",
    "test_two_tuners_share_one_study",
    "test_a_sweep_job_killed_before_its_first_checkpoint_counts_once",
)


# The files whose quick tests import a large library that the other quick tests do not: transformers (with a model:
# peft and scipy too) and scipy.stats. Their quick tests are one xdist group (`--dist loadgroup`, pytest.ini), run
# by one worker, so that only one worker pays those imports (split over both, each did: the fast tier took 28-34 s of
# user CPU time, 24-25 s grouped, on 2 idle cores on 2026-12-23; docs/tests.md). Their slow tests are spread as any
# other.
ONE_WORKER = (
    "test_rlhf_value_model.py",
    "test_rlhf_rm_order.py",
    "test_rlhf_tldr_math.py",
    "test_rlhf_run.py",
    "test_replication.py",
    "test_stats.py",
)


# The files whose slow tests share state that each process builds once, so that a worker running any of them pays for
# it: the RLHF files' module fixtures (the tiny models, the SFT policy and reward model cached under them, a two-update
# run), the Atari and continuous files' trained checkpoints, and test_docs.py's blocks (`run_block` first runs every
# earlier block its process has not run). The slow tests of each file are one group: split over both workers, each
# built the state (the docs blocks, 190 s of the two workers' time, ran up to twice).
SHARED_STATE = (
    "test_docs.py",
    "test_rlhf_imdb_run.py",
    "test_rlhf_tldr_run.py",
    "test_sppo_atari_run.py",
    "test_sa2c_atari_run.py",
    "test_continuous_discrete_run.py",
)


def pytest_collection_modifyitems(items):
    # lint first (tests/test_lint.py): seconds, and a failure there is worth seeing before the end-to-end runs (in one
    # process, as the fast tier runs; under `-n 2` it is the first of the tests in no group)
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: (item.path.name != "test_lint.py", rank.get(item.originalname, len(rank))))
    for item in items:
        slow = item.get_closest_marker("slow") is not None
        if item.path.name in ONE_WORKER and not slow:
            item.add_marker(pytest.mark.xdist_group("large-imports"))
        elif item.path.name in SHARED_STATE and slow:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))


def pytest_collection_finish(session):
    # What collection imported (torch, transformers, gymnasium, ...) lives to the end of the session: frozen out of
    # the cyclic collector's sight, so that each collection walks only what the tests made. pytest alone runs five at
    # the session's end (to surface unraisable exceptions): after the whole fast tier in one process (beside the authors'
    # sweep), each took 0.41 s of CPU time over that heap, 0.16 s with it frozen.
    gc.freeze()
