"""ARX-EFE agents: a group of scalar agents, one per plant output.

Contract: ``init(spec, params) -> beliefs``, ``update(beliefs, x, y)`` and
``act(spec, params, beliefs, x0) -> (u, info)``, each over all agents at once
(vmapped over the leading agent axis). Static structure lives in
:class:`AgentSpec`; the numbers a sweep varies live in :class:`AgentParams`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.agent import belief, efe, memory
from carx_jax.agent.belief import NormalGamma
from carx_jax.agent.efe import ActInfo, EFEParams
from carx_jax.agent.memory import MemorySpec
from carx_jax.types import Array


class AgentSpec(NamedTuple):
    """Static (shape- and branch-deciding) settings of the agent group."""

    memory: MemorySpec
    n_grid: int
    efe_form: str
    terms: tuple[str, ...]
    grid_search: str = "stationary"
    u_limits: tuple[float, float] = (-1.0, 1.0)  # (u_min, u_max): the control grid is a constant table


class AgentParams(NamedTuple):
    """Traced settings, one entry per agent where it varies by agent."""

    alpha0: Array  # ()
    beta0: Array  # ()
    lambda0: Array  # ()
    eta: Array  # ()
    goal_mean: Array  # (agents,)
    goal_var: Array  # (agents,)


def make_params(settings, dtype) -> AgentParams:
    """Traced params from an :class:`carx_jax.controllers.arx_efe.AgentConfig` (host NumPy arrays:
    building them runs nothing on a device)."""
    arr = lambda v: np.asarray(v, dtype=dtype)  # noqa: E731
    return AgentParams(
        alpha0=arr(settings.alpha0),
        beta0=arr(settings.beta0),
        lambda0=arr(settings.lambda0),
        eta=arr(settings.eta),
        goal_mean=arr(settings.goal_mean),
        goal_var=arr(settings.goal_var),
    )


def init(spec: AgentSpec, params: AgentParams) -> NormalGamma:
    """Prior beliefs, mu0 = 0 and Lambda0 = lambda0 I, stacked over agents."""
    n, d = spec.memory.n_agents, spec.memory.dim
    dtype = params.alpha0.dtype
    one = belief.NormalGamma(
        mean=jnp.zeros((d,), dtype),
        chol=jnp.sqrt(params.lambda0) * jnp.eye(d, dtype=dtype),
        alpha=params.alpha0,
        beta=params.beta0,
    )
    return jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, (n,) + leaf.shape), one)


def update(beliefs: NormalGamma, x: Array, y: Array, log_norm: Array | None = None) -> tuple[NormalGamma, Array]:
    """Every agent's Normal-Gamma update with its regressor x[i] and reading y[i].

    Returns the updated beliefs and the surprise -log p(y_i | x_i) under each agent's
    predictive *before* the update, (agents,). ``log_norm``: the predictive's
    normaliser, shared by all agents (see :func:`belief.student_t_logpdf`).
    """

    def one(b, xi, yi):
        post, pred = belief.observe(b, xi, yi)
        return post, -belief.student_t_logpdf(yi, pred, log_norm)

    return jax.vmap(one)(beliefs, x, y)


def act(spec: AgentSpec, params: AgentParams, beliefs: NormalGamma, x0: Array) -> tuple[Array, ActInfo]:
    """Each agent's MAP control over the grid of ``spec.u_limits``; x0 has 0 in the current-control slot."""
    efe_params = EFEParams(
        goal_mean=params.goal_mean,
        goal_var=params.goal_var,
        eta=jnp.broadcast_to(params.eta, params.goal_mean.shape),
    )
    choose = lambda b, x, p: efe.act(  # noqa: E731
        b,
        x,
        spec.memory.control_index,
        spec.u_limits,
        p,
        n_grid=spec.n_grid,
        form=spec.efe_form,
        terms=spec.terms,
        search=spec.grid_search,
    )
    return jax.vmap(choose)(beliefs, x0, efe_params)


def evaluate(spec: AgentSpec, params: AgentParams, beliefs: NormalGamma, x0: Array, u: Array) -> tuple[Array, ...]:
    """Each agent's (prediction mean, prediction variance, J) at the control ``u`` (agents,), with the
    same arithmetic as :func:`act` at its chosen control."""
    efe_params = EFEParams(goal_mean=params.goal_mean, goal_var=params.goal_var,
                           eta=jnp.broadcast_to(params.eta, params.goal_mean.shape))

    def one(b, x, p, ui):
        mom = efe.moments(b, x, spec.memory.control_index)
        pred_var = b.beta / (b.alpha - 1.0) * (mom.q0 + 2.0 * mom.w * ui + mom.p * ui * ui + 1.0)
        j = efe.efe_at(mom, ui, b, p, form=spec.efe_form, terms=spec.terms)
        return mom.m0 + mom.s * ui, pred_var, j

    return jax.vmap(one)(beliefs, x0, efe_params, u)


__all__ = [
    "ActInfo",
    "AgentParams",
    "AgentSpec",
    "EFEParams",
    "MemorySpec",
    "NormalGamma",
    "act",
    "belief",
    "efe",
    "evaluate",
    "init",
    "make_params",
    "memory",
    "update",
]
