"""Errors the CLI maps to its exit codes, raised by the modules it runs. They live here,
not in host/cli.py: under `python -m host.cli` that module is `__main__`, and a class a
module imported from `host.cli` would be another class that `cli.main` never catches."""


class OutputError(Exception):
    """The output cannot be written (exists, not writable) or served (a port in use):
    exit 5, nothing written."""
