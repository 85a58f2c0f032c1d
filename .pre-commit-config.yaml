# pre-commit hooks: `pip install pre-commit && pre-commit install` to run them on each
# commit, or `pre-commit run --all-files` once. The same ruff and mypy checks run in .ci/run.
# Recorded data is left byte for byte as written: the PDB model and benchmark outputs.
exclude: '^(synthetic/.*\.pdb|benchmarks/results_.*\.txt)$'
repos:
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v6.0.0
    hooks:
      - id: trailing-whitespace
      - id: end-of-file-fixer
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7    # keep in step with the ruff pinned in pyproject.toml's test extra
    hooks:
      - id: ruff-check    # lint only (the code is not ruff-formatted); config in pyproject.toml
  - repo: local
    hooks:
      # The core layers' type check, as configured in pyproject.toml ([tool.mypy] files):
      # run on the whole set, not the staged files, from the project's environment.
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
