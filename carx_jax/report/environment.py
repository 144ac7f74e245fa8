"""Warnings when the jobs of a sweep ran in different environments (run_info.json)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from carx_jax.report.jobs import Job

__all__ = ["ENV_KEYS", "env_warnings"]

#: Environment entries of run_info.json that should agree across the jobs of a sweep.
ENV_KEYS = ("carx_jax", "jax", "jaxlib", "numpy", "devices", "x64", "git_commit")

_MISSING = object()


def _text(v: Any) -> str:
    if v is _MISSING:
        return "(missing)"
    return v if isinstance(v, str) else json.dumps(v)


def env_warnings(jobs: Sequence[Job]) -> list[str]:
    """One line per entry of :data:`ENV_KEYS` that differs between jobs, naming the jobs of each value."""
    envs = [(j.name, j.env) for j in jobs if j.env is not None]
    out = []
    for key in ENV_KEYS:
        if not any(key in e for _, e in envs):
            continue
        groups: dict[str, list[str]] = {}
        for name, e in envs:
            groups.setdefault(_text(e.get(key, _MISSING)), []).append(name)
        if len(groups) > 1:
            parts = []
            for value, names in groups.items():
                shown = ", ".join(names[:5]) + (f", ... ({len(names)} in all)" if len(names) > 5 else "")
                parts.append(f"{value} (job{'s' if len(names) > 1 else ''} {shown})")
            out.append(f"jobs ran in different environments: {key} is " + "; ".join(parts))
    return out
