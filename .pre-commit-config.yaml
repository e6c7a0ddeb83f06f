# The same checks as `make test` runs before pytest; the hooks use the project's own .venv tools.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (src)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
