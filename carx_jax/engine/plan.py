"""A run's plan: the plant, the program groups, the chunk sizes and the traced inputs, before compiling.

:func:`make_plan` checks the configs (each alone, and a vectorised sweep's jobs
against each other), builds the plant and the groups, caps the chunk at the
episodes and checks it against free memory; :func:`compile_plan` gives the
compiled programs of :mod:`carx_jax.engine.program`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import plants
from carx_jax.config import ExperimentConfig
from carx_jax.engine import budget, program
from carx_jax.engine import tally as tl
from carx_jax.engine.groups import Group, build_controllers, layout_keys, make_groups
from carx_jax.engine.process import local_devices
from carx_jax.episode import Goal


class Plan(NamedTuple):
    cfgs: list[ExperimentConfig]
    jobs: int  # sweep values on a vmapped axis (0: one config, no such axis)
    plant: plants.Plant
    groups: list[Group]
    devices: int
    size: int  # episodes per chunk
    batch: int  # the compiled batch (size rounded up)
    n_chunks: int
    keep: int  # episodes whose trajectories are kept
    plant_params: Any  # (jobs, ...) when vectorised
    goal: Goal
    tol: Any

    @property
    def cfg(self) -> ExperimentConfig:
        return self.cfgs[0]

    @property
    def keep_lanes(self) -> int:
        """Episodes at the start of every chunk whose full trajectories a program returns."""
        return min(self.keep, self.batch)

    def widths(self, g: Group) -> dict[str, int]:
        """The per-step fields of group ``g`` and their widths."""
        sig = self.plant.signals
        out = {}
        for f in tl.step_fields(g.controller.summary_fields):
            if f == "control":
                out[f] = sig.n_inputs
            elif f in tl.BASE_STEP_FIELDS:
                out[f] = sig.n_outputs
            else:
                out[f] = int(np.prod(g.info[f].shape))
        return out

    def empty_acc(self, g: Group) -> np.ndarray:
        """Per-step sums before any episode: (steps, conditions, K) zeros."""
        return tl.acc_start(g.size, self.cfg.steps, self.widths(g))

    def empty_kept(self, g: Group) -> dict:
        """No kept trajectory: every recorded field with 0 episodes."""
        sig, steps, dt = self.plant.signals, self.cfg.steps, np.dtype(self.cfg.dtype)
        out = {f: np.zeros((0, steps, w), dt) for f, w in (("y", sig.n_outputs), ("u", sig.n_inputs),
                                                            ("z", sig.n_outputs), ("goal_nll", sig.n_outputs))}
        out.update({f: np.zeros((0, steps) + tuple(s.shape), s.dtype) for f, s in g.info.items()})
        return out


def make_plan(cfgs: list[ExperimentConfig], vectorize: bool) -> Plan:
    """Everything about a run that is decided before compiling (see the module docstring)."""
    built = [build_controllers(c) for c in cfgs]  # config.check: every controller built for its plant
    if vectorize:
        vectorizable(cfgs)
    cfg = cfgs[0]
    dtype = jnp.dtype(cfg.dtype)
    groups = make_groups(cfgs if vectorize else [cfg], built if vectorize else built[:1])
    n_dev = local_devices(cfg.mc.shard)
    jobs = len(cfgs) if vectorize else 0
    size, batch = budget.chunk_sizes(cfg.chunk_episodes, cfg.episodes, n_dev)
    budget.check_fits(batch, jobs, cfg.signals, groups, cfg.steps, cfg.dtype, chunk_label(cfg), n_devices=n_dev)
    plant = plants.build(cfg.plant, dtype)

    def stack(values):
        return jax.tree.map(lambda *xs: jnp.stack(xs), *values) if vectorize else values[0]

    plant_params = stack([plants.build(c.plant, dtype).params for c in cfgs]) if vectorize else plant.params
    # device arrays (the run then places them with the compiled programs' shardings once:
    # program.resident_inputs)
    groups = [g._replace(params=jax.tree.map(jnp.asarray, g.params)) for g in groups]
    plant_params = jax.tree.map(jnp.asarray, plant_params)
    goal = stack([Goal(jnp.asarray(c.agent.goal_mean, dtype), jnp.asarray(c.agent.goal_var, dtype)) for c in cfgs])
    tol = stack([jnp.asarray(c.stats.settle_tol, dtype) for c in cfgs])
    return Plan(list(cfgs), jobs, plant, groups, n_dev, size, batch, math.ceil(cfg.episodes / size),
                min(cfg.mc.keep_trajectories, cfg.episodes), plant_params, goal, tol)


def vectorizable(cfgs: list[ExperimentConfig]) -> None:
    """Raise ValueError unless the configs differ only in traced numbers (one compiled program)."""
    from carx_jax.engine.runfolder import diff_keys, fingerprint

    first = cfgs[0]
    plant0, layout0 = first.plant.static(), layout_keys(first)
    run0 = (first.seed, first.episodes, first.steps, first.dtype, first.condition_names, first.mc.chunk_size,
            first.mc.keep_trajectories)
    for i, cfg in enumerate(cfgs[1:], start=1):
        same = (cfg.plant.static() == plant0 and layout_keys(cfg) == layout0
                and (cfg.seed, cfg.episodes, cfg.steps, cfg.dtype, cfg.condition_names, cfg.mc.chunk_size,
                     cfg.mc.keep_trajectories) == run0)
        if not same:
            diff = [k.split(" ")[0] for k in diff_keys(fingerprint(first), fingerprint(cfg))]
            raise ValueError(
                f"mc.vectorize_sweep: job {i} differs from job 0 in {', '.join(diff)}, which changes the compiled "
                "function (shapes, branches or the episode layout); only numbers such as noise variance, eta, "
                "goals, masses, damping, stiffness, dt can share one. Run this sweep with -m instead."
            )


def check_chunk(cfg: ExperimentConfig) -> None:
    """ValueError when a chunk of ``cfg`` cannot fit in the free memory (nothing is compiled)."""
    n_dev = local_devices(cfg.mc.shard)
    _, batch = budget.chunk_sizes(cfg.chunk_episodes, cfg.episodes, n_dev)
    budget.check_fits(batch, 0, cfg.signals, make_groups([cfg]), cfg.steps, cfg.dtype, chunk_label(cfg),
                      n_devices=n_dev)


def chunk_label(cfg: ExperimentConfig) -> str:
    """``mc.chunk_size`` as a message shows it: the number, or ``auto (N)`` with the size it chose."""
    size = cfg.mc.chunk_size
    return f"auto ({cfg.chunk_episodes})" if size == "auto" else str(size)


def device_acc(plan: Plan, per_job: list[list[dict]]) -> list[dict]:
    """The groups' per-step sums as device inputs: ``per_job[j][g]`` stacked over jobs when vectorised."""
    return [jnp.stack([jnp.asarray(job[k]) for job in per_job]) if plan.jobs else jnp.asarray(per_job[0][k])
            for k in range(len(plan.groups))]


def compile_plan(plan: Plan, acc: list[dict]) -> program.Programs:
    cfg = plan.cfg
    return program.compile_programs(plan.plant, plan.groups, cfg.steps, cfg.dtype, plan.keep_lanes, plan.jobs,
                                    plan.devices, plan.batch, (plan.plant_params, plan.goal, plan.tol, acc))


__all__ = ["Plan", "check_chunk", "chunk_label", "compile_plan", "device_acc", "make_plan", "vectorizable"]
