"""The RLHF scripts' first updates, pinned: every scalar that a tiny seeded run of sppo_rlhf_imdb.py and of
sppo_rlhf_tldr.py logs at the evaluation before training (update 0), at updates 1 and 2, and at the final evaluation,
as the scripts logged them before `main()` was cut into named steps (issue 17). A refactor that changes any of
what is sampled, scored, normalised, stepped or logged moves some of these numbers far beyond the tolerance."""

import http.server
import json
import threading

import pytest
import rlhf_fixtures
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import sppo_rlhf_imdb
import sppo_rlhf_tldr

pytestmark = pytest.mark.slow  # end-to-end: two tiny runs of about a minute; the quick loop is -m "not slow"

# The run test files' tiny geometries (tests/test_rlhf_imdb_run.py, tests/test_rlhf_tldr_run.py), copied here so that
# an edit there cannot move the pins.
IMDB = [
    *("--rm-train-size", "1", "--rm-eval-size", "1", "--val-size", "8"),
    *("--trajectories-per-update", "8", "--minibatch-size", "4", "--micro-batch-size", "2", "--update-epochs", "2"),
    *("--prompt-len", "16", "--gen-len", "8", "--eval-prompts", "4", "--eval-ppl-reviews", "4"),
    *("--eval-batch-size", "4", "--ppl-len", "32", "--learning-rate", "1e-3", "--num-updates", "2"),
]
TLDR = [
    *("--val-size", "8", "--test-size", "8"),
    *("--trajectories-per-update", "8", "--minibatch-size", "4", "--micro-batch-size", "2", "--update-epochs", "2"),
    *("--prompt-len", "32", "--gen-len", "8", "--eval-prompts", "4", "--test-prompts", "4", "--eval-batch-size", "4"),
    *("--sft-steps", "3", "--sft-batch-size", "4", "--rm-max-len", "48", "--learning-rate", "1e-3"),
    *("--num-updates", "2"),
    *("--value-model", "shared"),  # the arrangement these were recorded with (before the adapter default)
]
TIMINGS = {"charts/generated_tokens_per_s", "charts/update_tokens_per_s"}  # wall-clock rates: not pinned

# Recorded with the code of commit 0765ff4 (before the refactor) on this project's 2-core x86-64 machine (Intel Xeon,
# AVX-512; torch 2.13.0+cpu, transformers 5.27.0, accelerate 1.16.0), one torch thread, as tensorboard stores them
# (float32). The refactored code reproduces them bit for bit there. The comparison allows 1e-6 relative (about 16
# float32 ulps) rather than equality: room for another CPU's or library version's last-bit rounding (a second torch
# thread moved some update-2 values by about 5e-7 relative here), and far less than any change of behaviour moves
# them (another sampled token, loss term or normalisation shifts a value by percent, not ppm). On an AMD EPYC the
# code of 0765ff4 itself misses them after the first optimizer step (KL at update 2 by 3.5e-5, the perplexities of
# the evaluation after training by 2e-6, IMDB's by up to 6e-5; update 1's mean actor loss, whose later minibatches
# follow a step, by 9e-6), where last-bit differences have passed through an optimizer step: each series' first value
# is held to 2e-5, the later ones to 1e-4, still far below what a change of behaviour moves. (Checked on that
# machine: the old code and this one give the same numbers, bit for bit.)
FIRST_UPDATES = {
    "imdb": {
        "charts/adv_sign_change_rate": [(1, 50.0), (2, 51.5625)],
        "charts/kl": [(1, 0.0), (2, 0.43665122985839844)],
        "charts/learning_rate": [(1, 0.0010000000474974513), (2, 0.0010000000474974513)],
        "charts/response_length": [(1, 8.0), (2, 8.0)],
        "charts/reward": [(1, 0.49482765793800354), (2, 0.49482670426368713)],
        "eval/gen_perplexity_ref": [(0, 34588.44140625), (2, 37676.9296875)],
        "eval/review_perplexity": [(0, 49742.625), (2, 49086.0703125)],
        "eval/reward": [(0, 0.4948217272758484), (2, 0.49482131004333496)],
        "losses/actor_loss": [(1, 1741.7364501953125), (2, -34.766204833984375)],
        "losses/approx_kl": [(1, 0.008144625462591648), (2, 0.0014939908869564533)],
        "losses/clipfrac": [(1, 0.1328125), (2, 0.0)],
        "losses/entropy": [(1, 10.81854248046875), (2, 10.818488121032715)],
        "losses/explained_variance": [(1, 0.0), (2, 0.05024021863937378)],
        "losses/policy_loss": [(1, -0.06237730756402016), (2, -0.032592929899692535)],
        "losses/reverse_loss": [(1, 4354.4189453125), (2, -86.874755859375)],
        "losses/value_clipfrac": [(1, 0.0), (2, 0.0)],
        "losses/value_loss": [(1, 0.07753229886293411), (2, 0.064459890127182)],
    },
    "tldr": {
        "charts/adv_sign_change_rate": [(1, 50.0), (2, 10.9375)],
        "charts/kl": [(1, 0.0), (2, 0.023512840270996094)],
        "charts/learning_rate": [(1, 0.0010000000474974513), (2, 0.0010000000474974513)],
        "charts/response_length": [(1, 8.0), (2, 8.0)],
        "charts/reward": [(1, -0.01162729598581791), (2, -0.011652541346848011)],
        "eval/gen_perplexity_ref": [(0, 27635.01953125), (2, 29059.384765625)],
        "eval/ref_perplexity": [(0, 49789.22265625), (2, 49372.65625)],
        "eval/response_length": [(0, 8.0), (2, 8.0)],
        "eval/rm_score": [(0, -0.01166127435863018), (2, -0.01163268182426691)],
        "eval/rm_win_rate": [(0, 0.0), (2, 0.5)],
        "eval/rouge_l": [(0, 0.0), (2, 0.0)],
        "losses/actor_loss": [(1, 144.2969970703125), (2, -86.96067810058594)],
        "losses/approx_kl": [(1, 0.0010336991399526596), (2, 0.0006717336364090443)],
        "losses/clipfrac": [(1, 0.0), (2, 0.0)],
        "losses/entropy": [(1, 10.818586349487305), (2, 10.81857967376709)],
        "losses/explained_variance": [(1, 0.0), (2, -250.0178680419922)],
        "losses/policy_loss": [(1, -0.02349555306136608), (2, -0.016510652378201485)],
        "losses/reverse_loss": [(1, 721.543701171875), (2, -434.76214599609375)],
        "losses/value_clipfrac": [(1, 0.0), (2, 0.0)],
        "losses/value_loss": [(1, 2.881520958908368e-05), (2, 2.2668800738756545e-05)],
        "test/gen_perplexity_ref": [(0, 27689.548828125), (2, 29233.359375)],
        "test/judge_failures": [(0, 0.0), (2, 0.0)],
        "test/judge_pairs": [(0, 4.0), (2, 4.0)],
        "test/judge_win_rate": [(0, 0.0), (2, 0.0)],
        "test/ref_perplexity": [(0, 48989.09765625), (2, 50136.609375)],
        "test/response_length": [(0, 8.0), (2, 8.0)],
        "test/rm_score": [(0, -0.011649474501609802), (2, -0.011648772284388542)],
        "test/rm_win_rate": [(0, 0.0), (2, 0.25)],
        "test/rouge_l": [(0, 0.0), (2, 0.0)],
    },
}


class Judge(http.server.BaseHTTPRequestHandler):
    """A local OpenAI-compatible judge that prefers the shorter summary (deterministic), as in test_rlhf_tldr_run."""

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        text = body["messages"][0]["content"]
        a = text.split("Summary A:\n", 1)[1].split("\n\nSummary B:", 1)[0]
        b = text.split("Summary B:\n", 1)[1].split("\n\nFIRST", 1)[0]
        choice = "A" if len(a) < len(b) else "B" if len(b) < len(a) else "tie"
        out = json.dumps({"choices": [{"message": {"content": f"Comparison: shorter.\nPreferred: {choice}"}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)

    def log_message(self, *a):
        pass


def logged(run_dir):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {
        tag: [(e.step, e.value) for e in acc.Scalars(tag)]
        for tag in sorted(acc.Tags()["scalars"])
        if tag not in TIMINGS
    }


def first_updates(task, root, monkeypatch):
    """Every non-timing scalar of the task's tiny two-update run, {tag: [(step, value), ...]}, with one torch thread."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TOKENIZERS_PARALLELISM", "false")
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    if task == "imdb":
        policy, rm, data = rlhf_fixtures.build(str(root / "models"))
        module, flags = sppo_rlhf_imdb, ["--policy", policy, "--reward-model", rm, "--dataset", data, *IMDB]
    else:
        policy, rm_base, data = rlhf_fixtures.build_tldr(str(root / "models"))
        module = sppo_rlhf_tldr
        flags = ["--policy", policy, "--rm-base", rm_base, "--dataset", data, "--cache-dir", str(root / "cache"), *TLDR]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Judge)
    threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True).start()  # shutdown() waits a poll
    if task == "tldr":  # the judge's path through the evaluation is pinned too (test/judge_*)
        flags += ["--judge-url", f"http://127.0.0.1:{server.server_address[1]}/v1"]
    args, checkpoint = module.parse_args([*flags, "--run-dir", str(root / "runs"), "--run-name", "r"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return logged(module.main(args, checkpoint))
    finally:
        torch.set_num_threads(threads)
        server.shutdown()


@pytest.mark.parametrize("task", FIRST_UPDATES)
def test_first_updates_match_the_values_recorded_before_the_refactor(task, tmp_path, monkeypatch):
    got = first_updates(task, tmp_path, monkeypatch)
    expected = FIRST_UPDATES[task]
    assert sorted(got) == sorted(expected)  # no tag lost, none added
    for tag, values in expected.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in values], tag
        (first, *later), (want, *rest) = [v for _, v in got[tag]], [v for _, v in values]
        assert first == pytest.approx(want, rel=2e-5, abs=1e-12), tag
        assert later == pytest.approx(rest, rel=1e-4, abs=1e-9), tag
