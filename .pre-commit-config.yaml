# ruff's lint and format checks on every commit: pip install pre-commit && pre-commit install.
# The rev matches the ruff that `make lint` installs; `make lint` also runs mypy.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff-check
      - id: ruff-format
