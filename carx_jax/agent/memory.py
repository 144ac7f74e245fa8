"""Autoregressive memories and the regressor layout (static structure, plain Python).

All agents share one history of outputs ``yhist`` (agents, H), most recent first,
and each keeps its past controls in ``uhist`` (agents, M_u), most recent first.
Agent i's regressor is

    x_i = [own y lags (M_y) | other agents' y lags (M_o each, agents in index
           order; coupled only) | own controls (M_u)],

gathered from the flat vector ``[yhist.ravel(), uhist.ravel()]`` with a static
index table, so one gather builds every agent's regressor. The first control
slot (index ``j``) is the current control when choosing u_k, and u_{k-1} when
scoring the reading y_k.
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

    @property
    def n_others(self) -> int:
        return self.n_agents - 1 if self.coupled else 0

    @property
    def history(self) -> int:
        """Length H of the shared output history."""
        return max(self.memory_y, self.memory_other_y if self.n_others else 0, 1)

    @property
    def dim(self) -> int:
        """Regressor length D."""
        return self.memory_y + self.n_others * self.memory_other_y + self.memory_u

    @property
    def control_index(self) -> int:
        """Position j of the current control in x."""
        return self.memory_y + self.n_others * self.memory_other_y

    def own_features(self) -> np.ndarray:
        """(agents, D) True where a slot of x is the agent's own (not another agent's output)."""
        own = np.ones((self.n_agents, self.dim), dtype=bool)
        own[:, self.memory_y : self.control_index] = False
        return own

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
            off = self.n_agents * h
            idx += [off + i * self.memory_u + lag for lag in range(self.memory_u)]
            rows.append(idx)
        return np.asarray(rows, dtype=np.int32).reshape(self.n_agents, self.dim)


class Memory(NamedTuple):
    yhist: Array  # (agents, H)
    uhist: Array  # (agents, M_u)


def init(spec: MemorySpec, dtype) -> Memory:
    return Memory(
        yhist=jnp.zeros((spec.n_agents, spec.history), dtype),
        uhist=jnp.zeros((spec.n_agents, spec.memory_u), dtype),
    )


def push(hist: Array, value: Array) -> Array:
    """Shift each row right by one and put ``value`` (agents,) in front."""
    return jnp.concatenate([value[:, None], hist[:, :-1]], axis=1)


def regressors(spec: MemorySpec, mem: Memory) -> Array:
    """Every agent's regressor, (agents, D)."""
    flat = jnp.concatenate([mem.yhist.ravel(), mem.uhist.ravel()])
    return flat[jnp.asarray(spec.gather_index())]
