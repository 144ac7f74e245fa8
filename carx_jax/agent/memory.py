"""Autoregressive memories and the regressor layout (static structure, plain Python).

All agents share one history of outputs ``yhist`` (agents, H), most recent first,
and one history of their controls ``uhist`` (agents, U), most recent first.
Agent i's regressor is

    x_i = [own y lags (M_y) | other agents' y lags (M_o each, agents in index
           order; coupled only) | own controls (M_u) | other agents' controls
           (M_ou each, agents in index order; coupled only)],

gathered from the flat vector ``[yhist.ravel(), uhist.ravel()]`` with a static
index table, so one gather builds every agent's regressor. The first control
slot (index ``j``) is the current control when choosing u_k, and u_{k-1} when
scoring the reading y_k; likewise the first slot of another agent's controls
holds its u_{k-1} when scoring y_k, and, when choosing u_k (the agents choose at
once, so nobody knows the others' u_k), its u_{k-1} again: each agent assumes
the others hold their last control.

Which of these slots an agent really uses (the coupling topology, passive
agents without controls) is a mask over this one layout (:meth:`MemorySpec.features`):
a masked slot is held at exactly 0, so its coefficient keeps the prior to the bit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from carx_jax.types import Array


class MemorySpec(NamedTuple):
    """Static memory structure of a group of agents."""

    n_agents: int
    memory_y: int
    memory_u: int
    memory_other_y: int
    coupled: bool
    memory_other_u: int = 0

    @property
    def n_others(self) -> int:
        return self.n_agents - 1 if self.coupled else 0

    @property
    def history(self) -> int:
        """Length H of the shared output history."""
        return max(self.memory_y, self.memory_other_y if self.n_others else 0, 1)

    @property
    def control_history(self) -> int:
        """Length U of the control history."""
        return max(self.memory_u, self.memory_other_u if self.n_others else 0, 1)

    @property
    def dim(self) -> int:
        """Regressor length D."""
        return self.memory_y + self.n_others * (self.memory_other_y + self.memory_other_u) + self.memory_u

    @property
    def control_index(self) -> int:
        """Position j of the current control in x."""
        return self.memory_y + self.n_others * self.memory_other_y

    def own_features(self) -> np.ndarray:
        """(agents, D) True where a slot of x is the agent's own (not another agent's output or control)."""
        return self.features(np.zeros((self.n_agents, self.n_agents), bool))

    def features(self, sees: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """(agents, D) bool: the slots agent i uses, when it sees agent j's memories where ``sees[i, j]``
        (the diagonal is ignored) and agent j has controls where ``active[j]`` (default: all)."""
        n, h = self.n_agents, self.memory_other_y
        active = np.ones(n, bool) if active is None else np.asarray(active, bool)
        mask = np.zeros((n, self.dim), dtype=bool)
        for i in range(n):
            row = [True] * self.memory_y
            others = [j for j in range(n) if j != i] if self.coupled else []
            for j in others:
                row += [bool(sees[i, j])] * h
            row += [bool(active[i])] * self.memory_u
            for j in others:
                row += [bool(sees[i, j] and active[j])] * self.memory_other_u
            mask[i] = row
        return mask

    def gather_index(self) -> np.ndarray:
        """(agents, D) positions into [yhist.ravel(), uhist.ravel()]."""
        h = self.history
        rows = []
        for i in range(self.n_agents):
            idx = [i * h + lag for lag in range(self.memory_y)]
            if self.coupled:
                for other in range(self.n_agents):
                    if other != i:
                        idx += [other * h + lag for lag in range(self.memory_other_y)]
            off, uh = self.n_agents * h, self.control_history
            idx += [off + i * uh + lag for lag in range(self.memory_u)]
            if self.coupled:
                for other in range(self.n_agents):
                    if other != i:
                        idx += [off + other * uh + lag for lag in range(self.memory_other_u)]
            rows.append(idx)
        return np.asarray(rows, dtype=np.int32).reshape(self.n_agents, self.dim)


class Memory(NamedTuple):
    yhist: Array  # (agents, H)
    uhist: Array  # (agents, U)


def init(spec: MemorySpec, dtype) -> Memory:
    return Memory(
        yhist=jnp.zeros((spec.n_agents, spec.history), dtype),
        uhist=jnp.zeros((spec.n_agents, spec.control_history), dtype),
    )


def push(hist: Array, value: Array) -> Array:
    """Shift each row right by one and put ``value`` (agents,) in front."""
    return jnp.concatenate([value[:, None], hist[:, :-1]], axis=1)


def regressors(spec: MemorySpec, mem: Memory) -> Array:
    """Every agent's regressor, (agents, D)."""
    flat = jnp.concatenate([mem.yhist.ravel(), mem.uhist.ravel()])
    return flat[jnp.asarray(spec.gather_index())]
