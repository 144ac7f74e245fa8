"""The host side of a run: each job's per-episode results, chunk files, and the final results."""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import jax
import numpy as np

from carx_jax import io
from carx_jax.config import ExperimentConfig
from carx_jax.engine import runfolder
from carx_jax.engine import tally as tl
from carx_jax.engine.program import ChunkOutput
from carx_jax.types import Trajectory

log = logging.getLogger("carx_jax.montecarlo")


class Fields(dict):
    """A dict of arrays whose entries also read as attributes (``kept.u`` is ``kept["u"]``)."""

    def __getattr__(self, name: str):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def trajectory(self) -> Trajectory:
        """The paper agent's Trajectory of these fields (an ARX-EFE condition's)."""
        return Trajectory(**{f: self[f] for f in Trajectory._fields})


class ConditionResult(NamedTuple):
    """Everything kept of one condition's episodes."""

    controller: str
    summaries: dict[str, np.ndarray]  # metric -> (episodes, agents); "finite" -> (episodes,)
    per_step: dict[str, dict[str, np.ndarray]]  # field -> {"s1", "s2": (steps, width), "n": (steps,)}
    kept: Fields  # field -> (kept, steps, width)
    seconds: float  # wall time of the chunks run now, all conditions together
    compile_seconds: float  # of which the first call (compilation and one chunk)


def recorded_fields(step) -> dict[str, Any]:
    """A Step's recorded fields by name: y, u, z, goal_nll and the controller's info fields."""
    return {"y": step.y, "u": step.u, "z": step.z, "goal_nll": step.goal_nll, **step.info._asdict()}


class Job:
    """One job's accumulating results."""

    def __init__(self, cfg: ExperimentConfig, run_dir, plan):
        self.cfg, self.run_dir, self.plan = cfg, run_dir, plan
        self.drives = cfg.signals.drives
        names = cfg.condition_names
        self.parts: dict[str, list] = {c: [] for c in names}
        self.kept: dict[str, list] = {c: [] for c in names}
        self.finite = {c: 0 for c in names}
        self.acc: list[Any] = [plan.empty_acc(g) for g in plan.groups]  # per group: field -> (s1, s2)

    def apply(self, data: dict[str, np.ndarray]) -> None:
        """Take a saved chunk as if it had just been run."""
        for k, g in enumerate(self.plan.groups):
            for c in g.names:
                own = {key[len(c) + 1:]: v for key, v in data.items() if key.startswith(f"{c}/")}
                self.parts[c].append({key: v for key, v in own.items() if not key.startswith(("kept/", "acc/"))})
                self.kept[c].append({key[5:]: v for key, v in own.items() if key.startswith("kept/")})
                self.finite[c] = int(own["acc/n"])
            widths = self.plan.widths(g)
            self.acc[k] = tl.acc_join({f: (np.stack([data[f"{c}/acc/s1/{f}"] for c in g.names], axis=1),
                                           np.stack([data[f"{c}/acc/s2/{f}"] for c in g.names], axis=1))
                                       for f in widths}, widths)

    def add(self, index: int, lo: int, hi: int, outs: list[tuple[ChunkOutput, Any]], kept_here: bool) -> None:
        """Take chunk ``index`` (episodes [lo, hi)) from each group's lanes, lane e * C + c: per group
        the chunk's output and the per-step sums after it."""
        record: dict[str, np.ndarray] = {"episodes": np.asarray([lo, hi]),
                                         runfolder.SOURCE_KEY: np.asarray(runfolder.engine_source()),
                                         runfolder.RUNTIME_KEY: np.asarray(runfolder.engine_runtime()),
                                         runfolder.PLATFORM_KEY: np.asarray(runfolder.engine_platform())}
        n, cfg = hi - lo, self.cfg
        for k, (g, (out, acc)) in enumerate(zip(self.plan.groups, outs)):
            self.acc[k] = acc
            host_acc = tl.acc_fields(np.asarray(acc), self.plan.widths(g)) if self.run_dir is not None else None
            for c, name in enumerate(g.names):
                own = lambda a, c=c, C=g.size: np.asarray(a)[c::C][:n]  # noqa: E731
                summ = tl.episode_summaries(tl.Tally(*jax.tree.map(own, tuple(out.tally))), own(out.final_z),
                                            own(out.final_u), cfg.steps, cfg.agent.goal_mean, self.drives,
                                            g.controller.summary_fields)
                self.finite[name] += int(summ["finite"].sum())
                kept = {}
                if kept_here:
                    n_keep = min(self.plan.keep, hi) - lo
                    kept = {f: np.ascontiguousarray(np.moveaxis(np.asarray(v)[:, c::g.size][:, :n_keep], 0, 1))
                            for f, v in recorded_fields(out.kept).items()}
                self.parts[name].append(summ)
                self.kept[name].append(kept)
                record.update({f"{name}/{key}": v for key, v in summ.items()})
                record.update({f"{name}/kept/{f}": v for f, v in kept.items()})
                if host_acc is not None:
                    record[f"{name}/acc/n"] = np.asarray(self.finite[name])
                    for f, (s1, s2) in host_acc.items():
                        record[f"{name}/acc/s1/{f}"], record[f"{name}/acc/s2/{f}"] = s1[:, c], s2[:, c]
        if self.run_dir is not None:
            io.write_npz(runfolder.chunk_path(self.run_dir, index), record)

    def results(self, seconds: float, compile_seconds: float) -> dict[str, ConditionResult]:
        out = {}
        steps = self.cfg.steps
        for k, g in enumerate(self.plan.groups):
            acc = tl.acc_fields(np.asarray(self.acc[k]), self.plan.widths(g))
            empty = self.plan.empty_kept(g)
            for c, name in enumerate(g.names):
                summaries = {key: np.concatenate([p[key] for p in self.parts[name]]) for key in self.parts[name][0]}
                parts = [p for p in self.kept[name] if p]
                kept = Fields({f: np.concatenate([p[f] for p in parts]) if parts else empty[f] for f in empty})
                n = np.full((steps,), self.finite[name], np.int64)
                per_step = {f: {"s1": s1[:, c], "s2": s2[:, c], "n": n} for f, (s1, s2) in acc.items()}
                out[name] = ConditionResult(g.controller.name, summaries, per_step, kept, seconds, compile_seconds)
                log.info("%s: %d episodes, %d diverged", name, self.cfg.episodes, int((~summaries["finite"]).sum()))
        return {c: out[c] for c in self.cfg.condition_names}


__all__ = ["ConditionResult", "Fields", "Job", "recorded_fields"]
