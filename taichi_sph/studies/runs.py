"""The runs a study reads: those of a sweep that finished and report the stage the study is about."""

from __future__ import annotations

from typing import Iterator


def finished(runs: list[dict], section: str) -> Iterator[tuple[dict, dict]]:
    """(run, run[section]) for every run whose status is ok and whose metrics hold that stage's section."""
    for run in runs:
        data = run.get(section)
        if run.get("status") == "ok" and isinstance(data, dict):
            yield run, data
