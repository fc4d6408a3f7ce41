"""Sibling scripts keep some code in both on purpose (the algorithm and its env pipeline stay in each script; the
harness is symrl_utils'): every function or class that two siblings both define must be the same text, or be named
here with the reason it differs. A new copy that drifts fails here. (tests/test_faults.py checks that no script
carries a copy of the harness.)"""

import ast
import os

import pytest
from conftest import ROOT

ALGORITHM = {
    "Args": "each algorithm's flags and defaults",
    "parse_args": "each algorithm's checks of them",
    "main": "the update: PPO's epochs of minibatches, A2C's one step",
}
SIBLINGS = {
    ("sppo_atari", "sa2c_atari"): {**ALGORITHM, "gae": "docstring only: A2C's n-step reading of lambda = 1"},
    ("sppo_continuous_discrete", "sa2c_continuous_discrete"): {
        **ALGORITHM,
        "gae": "docstring only: A2C's n-step reading",
    },
    ("sppo_rlhf_imdb", "sppo_rlhf_tldr"): {
        "Args": "the tasks' data, models and evaluation flags",
        "parse_args": "their checks",
        "main": "the same steps in the same order; TL;DR also asks the judge and evaluates a test split",
        "encode_prompts": "TL;DR prompts end with a fixed suffix that is never cut",
        "generate": "IMDB samples exactly --gen-len tokens; TL;DR stops at end-of-text and decodes greedily to evaluate",
        "Run": "each task's data (reviews; documents, summaries, test set, judge) and TL;DR's LoRA dropout modules",
        "load_data": "reviews and their labels; documents, summaries and topics",
        "build_models": "TL;DR also asks the judge once, checks the lengths and runs the SFT warm start",
        "load_models": "each task's reward model checks and records (accuracy; SFT and pairwise accuracy)",
        "set_up_training": "IMDB's LoRA has no dropout and its prompts are cut from reviews; TL;DR's eval and test sets",
        "sample": "continuations of prompts; summaries of documents, greedy in evaluation",
        "rollout": "prompts cut from reviews; whole documents",
        "score_rollout": "a classifier's positive probability of the text; a pairwise score of (summary, document)",
        "update_policy": "TL;DR switches LoRA's dropout on for the update's forward passes",
        "log_update": "TL;DR's line adds the summaries' length",
        "evaluate": "reward and perplexities (IMDB); RM score, win rates, ROUGE-L and the judge (TL;DR)",
        "write_summary": "TL;DR's summary adds the SFT record and the test set's before and after",
    },
}


def definitions(name):
    """The script's top-level functions and classes, and its source's lines."""
    source = open(os.path.join(ROOT, f"{name}.py")).read()
    nodes = {n.name: n for n in ast.parse(source).body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    return nodes, source.splitlines(keepends=True)


def text(lines, node):
    """A top-level definition's lines, as written (ast.get_source_segment splits the whole file again each call)."""
    return "".join(lines[node.lineno - 1 : node.end_lineno])


def without_docstring(node):
    node = ast.parse(ast.unparse(node)).body[0]
    if node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
        node.body = node.body[1:]
    return ast.dump(node)


@pytest.mark.parametrize("pair", SIBLINGS, ids=lambda p: " = ".join(p))
def test_siblings_share_their_common_code_verbatim(pair):
    (a, a_lines), (b, b_lines) = definitions(pair[0]), definitions(pair[1])
    allowed = SIBLINGS[pair]
    common = sorted(set(a) & set(b))
    assert len(common) >= 5, common  # the parse found the scripts' definitions
    for name in common:
        if name in allowed:
            if allowed[name].startswith("docstring only"):
                assert without_docstring(a[name]) == without_docstring(b[name]), name
            continue
        assert text(a_lines, a[name]) == text(b_lines, b[name]), (
            f"{name} differs between {pair[0]}.py and {pair[1]}.py: make them one text, or say here why not"
        )
    assert set(allowed) <= set(common), set(allowed) - set(common)  # no stale entry
