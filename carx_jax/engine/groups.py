"""Conditions as program groups: which conditions share one compiled program, and their params.

Conditions whose controllers have the same name and layout run in one program,
side by side: lane ``e * C + c`` of a batch is episode ``e`` under the group's
condition ``c``. Their params are merged leaf by leaf: a leaf equal in every
condition (and every sweep job) stays shared, the others are stacked on a
leading condition axis and become per-lane (the coupled and uncoupled ARX-EFE
agents differ only in their feature mask). Groups of other layouts get a
program each; every group runs on the same per-episode noise.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import controllers
from carx_jax.config import ExperimentConfig


class Group(NamedTuple):
    names: tuple[str, ...]  # its conditions, in the run's order
    controller: controllers.Controller  # the first condition's (its functions serve the group)
    params: Any  # merged params (a leading jobs axis for a vectorised sweep)
    stacked: tuple[bool, ...]  # per leaf of params: one row per condition (True) or shared (False)
    info: dict  # the controller's info fields: name -> ShapeDtypeStruct of one step of one episode
    state: Any  # the controller state's shapes, one episode

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def axes(self) -> Any:
        """The vmap axes of the per-lane params: 0 for a per-condition leaf, None for a shared one."""
        treedef = jax.tree.structure(self.controller.params)
        return jax.tree.unflatten(treedef, [0 if s else None for s in self.stacked])

    @property
    def key(self) -> Any:
        """Everything about the group that decides its compiled program."""
        return (self.names, self.controller.name, self.controller.layout, self.controller.summary_fields,
                self.controller.uses_key, self.controller.compile_options, self.stacked)


def build_controllers(cfg: ExperimentConfig) -> dict[str, controllers.Controller]:
    """Every condition's controller, built for ``cfg``'s plant (host-side; nothing compiled)."""
    return {c.name: controllers.build(c.controller, cfg.settings(c.name), cfg.context(c.name)) for c in cfg.conditions}


def _same(leaves: list) -> bool:
    first = np.asarray(leaves[0])
    return all(np.asarray(x).dtype == first.dtype and np.array_equal(np.asarray(x), first) for x in leaves[1:])


def layout_keys(cfg: ExperimentConfig) -> list[tuple]:
    """What decides each condition's compiled code, in order (host-side: nothing is traced)."""
    return [(name, c.name, c.layout, c.summary_fields, c.uses_key, c.compile_options)
            for name, c in build_controllers(cfg).items()]


def make_groups(cfgs: list[ExperimentConfig], built: list[dict] | None = None) -> list[Group]:
    """The program groups of a run (``cfgs``: one config, or the jobs of a vectorised sweep,
    which share conditions and layouts; then the params get a leading jobs axis). ``built``:
    each config's :func:`build_controllers`, when the caller has them already."""
    built = [build_controllers(cfg) for cfg in cfgs] if built is None else built
    order: dict[Any, list[str]] = {}
    for name, ctrl in built[0].items():
        order.setdefault((ctrl.name, ctrl.layout, ctrl.compile_options), []).append(name)
    groups = []
    for names in order.values():
        per_job = [[b[n].params for n in names] for b in built]  # [job][condition] -> params pytree
        treedef = jax.tree.structure(per_job[0][0])
        flat = [[jax.tree.leaves(p) for p in job] for job in per_job]  # [job][condition][leaf]
        n_leaves = len(flat[0][0])
        shared = [all(_same([flat[j][c][k] for c in range(len(names))]) for j in range(len(cfgs)))
                  for k in range(n_leaves)]

        def merged(job: int):
            leaves = [np.asarray(flat[job][0][k]) if shared[k] else np.stack([np.asarray(flat[job][c][k])
                                                                              for c in range(len(names))])
                      for k in range(n_leaves)]
            return jax.tree.unflatten(treedef, leaves)

        params = merged(0) if len(cfgs) == 1 else jax.tree.map(lambda *xs: np.stack(xs), *[merged(j)
                                                                                         for j in range(len(cfgs))])
        ctrl = built[0][names[0]]
        state, info = step_shapes(ctrl, cfgs[0])
        groups.append(Group(tuple(names), ctrl, params, tuple(not s for s in shared), info, state))
    return groups


_SHAPES: dict = {}


def step_shapes(ctrl: controllers.Controller, cfg: ExperimentConfig) -> tuple[Any, dict]:
    """(state, info) shapes of one episode's controller (traced abstractly once per layout: nothing runs)."""
    params = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), ctrl.params)
    key = (ctrl.name, ctrl.layout, cfg.signals.n_outputs, cfg.dtype, ctrl.uses_key, str(params))
    if key not in _SHAPES:
        y0 = jax.ShapeDtypeStruct((cfg.signals.n_outputs,), np.dtype(cfg.dtype))
        rng = jax.ShapeDtypeStruct((), jax.random.key(0).dtype) if ctrl.uses_key else None
        # abstract evaluation, shapes only: nothing is compiled, so JAX_LOG_COMPILES has nothing to say
        with jax.log_compiles(False):
            state = jax.eval_shape(ctrl.init, params, y0)
            if ctrl.info is not None:  # declared by the factory: no need to trace the step
                info = dict(ctrl.info)
            else:
                _, _, traced = jax.eval_shape(ctrl.step, params, state, y0, rng)
                if not hasattr(traced, "_asdict"):
                    raise TypeError(f"the {ctrl.name} controller's step must return its info as a NamedTuple, "
                                    f"got {type(traced)}")
                info = traced._asdict()
        _SHAPES[key] = (state, info)
    return _SHAPES[key]


def info_shapes(ctrl: controllers.Controller, cfg: ExperimentConfig) -> dict:
    """The shapes of one step's ``info`` fields."""
    return step_shapes(ctrl, cfg)[1]


def per_lane(params: Any, stacked: tuple[bool, ...], episodes: int) -> Any:
    """The group's params for a batch of ``episodes``: per-condition leaves tiled to one row per
    lane (lane e * C + c gets condition c's row), shared leaves unchanged."""
    leaves, treedef = jax.tree.flatten(params)
    tiled = [jnp.tile(x, (episodes,) + (1,) * (x.ndim - 1)) if s else x for x, s in zip(leaves, stacked)]
    return jax.tree.unflatten(treedef, tiled)


__all__ = ["Group", "build_controllers", "make_groups", "per_lane"]
