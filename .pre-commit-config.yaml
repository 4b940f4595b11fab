# pre-commit install   (once per clone; `make lint` runs the same checks)
# Both hooks use the project's virtualenv (make install-test), so they need no network and check
# with the pinned versions in constraints.txt.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (pplkit/)
        entry: .venv/bin/python -m mypy
        language: system
        types: [python]
        pass_filenames: false
        files: ^pplkit/
