"""Lint and format: `ruff check` and `ruff format --check` over the repository, with pyproject.toml's settings.

Run first (tests/conftest.py orders it so): a lint failure is reported before the minutes of end-to-end runs.
ruff is pinned in requirements-dev.txt, so its verdicts do not move under us; fix a failure with
`ruff check --fix . && ruff format .` (or install the pre-commit hook: `pre-commit install`).
"""

import subprocess
import sys

import pytest
from conftest import ROOT

PINNED = "0.17.5"


def ruff(*argv):
    return subprocess.run([sys.executable, "-m", "ruff", *argv], cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module", autouse=True)
def pinned_ruff():
    out = ruff("--version")
    assert out.returncode == 0, "ruff is not installed: pip install -r requirements-dev.txt"
    assert out.stdout.split()[-1] == PINNED, f"{out.stdout.strip()}: requirements-dev.txt pins ruff {PINNED}"


def test_ruff_check_passes():
    out = ruff("check", "--output-format", "concise", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_ruff_format_leaves_every_file_unchanged():
    out = ruff("format", "--check", ".")
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_pre_commit_hook_runs_the_same_ruff():
    config = open(f"{ROOT}/.pre-commit-config.yaml").read()
    assert f"rev: v{PINNED}" in config and "id: ruff-check" in config and "id: ruff-format" in config
