"""A helper of the tests: a TOML configuration file of numbers."""

from pathlib import Path


def write_toml(path: Path, data: dict) -> Path:
    """``{section: {key: number}}`` written to ``path`` as TOML; returns ``path``."""
    lines = []
    for sec, table in data.items():
        lines += [f"[{sec}]", *(f"{k} = {v!r}" for k, v in table.items())]
    path.write_text("\n".join(lines) + "\n")
    return path
