# pre-commit install   (once per clone; then every commit is checked as CI checks it: tests/test_lint.py)
# The rev is the ruff that requirements-dev.txt pins; tests/test_lint.py holds the two equal.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.5
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
