"""Planning H steps ahead: every agent's horizon-H expected free energy as affine maps of the joint
plan, and the nested optimisation of coupled agents (Jacobi, Gauss-Seidel, the team's sum).

The objective (paper Secs. 3.3-3.4, pinned in issue 10). At step k, after the belief update,
every agent i plans v_i = (v_i1, ..., v_iH) in [u_min, u_max]^H and applies v_i1. The
beliefs stay fixed over the plan. The regressor phi_it of step t is today's x(u) with the
memories rolled forward: the output slots hold the readings up to y_k and then the
*predicted means* m_js = mu_j' phi_js of the steps s < t (the agent's own and, for a
coupled agent, the other agents', under their plans); the own control slots hold v_it,
v_i,t-1, ..., v_i1, then the real past controls. With r_it = 1 + phi_it' Lambda_i^-1 phi_it,

    J_i(V) = sum_t [ (m_it - m*_i)^2 / (2 v*_i) + beta_i/(alpha_i - 1) r_it / (2 v*_i)
                     - ln(r_it) / 2 + eta v_it^2 / 2 ],

each term switchable, ``efe_form=legacy`` doubling the first three. H = 1 is the one-step
objective of :mod:`carx_jax.agent.efe`.

The rolled-forward regressors are affine in the joint plan V (agents, H): phi = X0 + G vec(V)
(:func:`affine_regressors`, the linear part taken exactly by forward-mode differentiation of
the rollout). With z = L^-1 phi (Lambda = L L') and m = mu' phi, every agent's J is a
:class:`carx_jax.agent.problem.Problem` over the plans it is minimised over (its closed forms
and Gram form are there); :mod:`carx_jax.agent.optimise` minimises one (Newton, optax,
restarts), and :func:`solve` runs the nested solvers over the agents' problems.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.agent.optimise import PlanSpec, minimise, projected_gradient
from carx_jax.agent.problem import Problem, causal_prefix, grad_hess, value
from carx_jax.linalg import apply as _apply
from carx_jax.linalg import ldl_solve
from carx_jax.linalg import sum_axis as _sum
from carx_jax.types import Array

SOLVERS = ("jacobi", "gauss_seidel", "team")

#: XLA options the planner's programs compile with on a CPU (the controller's ``compile_options``):
#: XLA's older loop emitters instead of its MLIR fusion emitters generate the kernels. The same
#: arithmetic, fused into other kernels, so the plans move at round-off; 1.1-1.2x faster warm at
#: H = 5 (docs/planning.md, Speed). The one-step agents gain nothing warm and keep XLA's default
#: (with it their recorded J and predictive variance move at round-off, so their pinned numbers would).
CPU_COMPILE_OPTIONS = (("xla_cpu_use_fusion_emitters", False),)


# --------------------------------------------------------------------------- the agents' problems


class Objective(NamedTuple):
    """Every agent's J as affine maps of the joint plan vec(V) (N H,): see :class:`Problem`."""

    d: Array  # (N, H)   m_it - m*_i at V = 0
    g: Array  # (N, H, NH)
    f: Array  # (N, H, D)
    F: Array  # (N, H, D, NH)
    a: Array  # (N,)
    b: Array  # (N,)
    c: Array  # (N,)
    eta: Array  # (N,)  eta / 2 (the control prior's weight), 0 when the term is off


def affine_regressors(rollout: Callable[[Array], Array], n_agents: int, horizon: int, dtype) -> tuple[Array, Array]:
    """(X0, G) with rollout(V) = X0 + G vec(V): X0 (N, H, D), G (N, H, D, N H).

    ``rollout`` is affine in V, so its forward-mode derivative is its linear part, exactly.
    """
    zero = jnp.zeros((n_agents, horizon), dtype)
    x0, lin = jax.linearize(rollout, zero)
    basis = jnp.eye(n_agents * horizon, dtype=dtype).reshape(n_agents * horizon, n_agents, horizon)
    cols = jax.vmap(lin)(basis)  # (NH, N, H, D)
    return x0, jnp.moveaxis(cols, 0, -1)


def objective(beliefs, x0: Array, G: Array, goal_mean: Array, goal_var: Array, eta: Array, *, form: str,
              terms: tuple[str, ...], forward: Callable) -> Objective:
    """The agents' closed-form objective from the rolled-forward regressors (one belief per agent)."""
    scale = 1.0 if form == "paper" else 2.0
    n, h, dim = x0.shape
    zero = jnp.zeros((n,), x0.dtype)
    goal_var, eta = jnp.asarray(goal_var, x0.dtype), jnp.asarray(eta, x0.dtype)
    a = scale / (2.0 * goal_var) + zero if "goal" in terms else zero
    b = scale * beliefs.beta / (beliefs.alpha - 1.0) / (2.0 * goal_var) + zero if "variance" in terms else zero
    c = scale * 0.5 + zero if "info_gain" in terms else zero
    e = 0.5 * eta + zero if "control_prior" in terms else zero

    def one(mean, chol, xi, gi):
        rhs = jnp.concatenate([xi.T, gi.transpose(1, 0, 2).reshape(dim, -1)], axis=1)  # (D, H + H NH)
        sol = forward(chol, rhs)
        f = sol[:, :h].T
        F = sol[:, h:].reshape(dim, h, -1).transpose(1, 0, 2)
        d = _sum(mean[None, :] * xi, -1)
        g = _sum(mean[None, :, None] * gi, 1)
        return d, g, f, F

    d, g, f, F = jax.vmap(one)(beliefs.mean, beliefs.chol, x0, G)
    return Objective(d=d - jnp.asarray(goal_mean, x0.dtype)[:, None], g=g, f=f, F=F, a=a, b=b, c=c, eta=e)


def _own_problem(ob: Objective, i, V: Array, lo: float, hi: float) -> Problem:
    """Agent i's problem over its own plan (H,), the others' plans held at V."""
    n, h = V.shape
    own = (jnp.arange(n) == i)[:, None]
    others = jnp.where(own, 0.0, V).reshape(-1)
    pick = lambda m: m.reshape(m.shape[:-1] + (n, h))[..., i, :]  # noqa: E731
    d, g, f, F = ob.d[i], ob.g[i], ob.f[i], ob.F[i]
    full = jnp.full((h,), 1.0, V.dtype)
    return Problem(
        d=(d + _apply(g, others))[None], g=pick(g)[None], f=(f + _apply(F, others))[None], F=pick(F)[None],
        a=ob.a[i][None], b=ob.b[i][None], c=ob.c[i][None], e=ob.eta[i] * full, lo=lo * full, hi=hi * full,
    )


def team_problem(ob: Objective, active: np.ndarray, lo: float, hi: float) -> Problem:
    """The sum of every agent's J over every actuated agent's plan (a passive agent's plan is held
    at 0 by a box [0, 0])."""
    n, h = ob.d.shape
    act = jnp.repeat(jnp.asarray(active, ob.d.dtype), h)
    eta = jnp.repeat(ob.eta, h) * act
    return Problem(d=ob.d, g=ob.g, f=ob.f, F=ob.F, a=ob.a, b=ob.b, c=ob.c, e=eta, lo=lo * act, hi=hi * act)


class PlanInfo(NamedTuple):
    """What the planner reports per agent: its J at the plan, the Laplace variance of its first
    control, the final projected-gradient norm and the nested iteration's last plan change."""

    efe: Array  # J_i(V)
    u_var: Array  # (Hessian of J_i over the own plan)^-1 [0, 0]: negative where J_i is not convex there; 0: passive
    grad_norm: Array  # |v_i - clip(v_i - grad_i J_i)|
    nested_residual: Array  # max_t |v_it(last iteration) - v_it(the one before)|


def solve(ob: Objective, warm: Array, spec: PlanSpec, active: np.ndarray, limits: tuple[float, float],
          coupled: bool, causal: bool = False) -> tuple[Array, PlanInfo]:
    """Every agent's plan (N, H) by the nested solver of ``spec``, from the warm plans (N, H).

    ``causal``: step t's regressors depend on the plans' controls up to step t only, as every
    rolled-forward objective's do (:func:`carx_jax.agent.problem.causal_prefix`); the best responses then
    skip the exact zeros of the later controls' columns.
    """
    lo, hi = limits
    n, h = warm.shape
    act = jnp.asarray(active)[:, None]
    V = jnp.where(act, warm, 0.0)
    iters = spec.iters if coupled else 1  # separate agents: one best response is the fixed point
    prev = V
    if spec.solver == "team":
        lead = int(np.flatnonzero(active)[0]) * h
        prev, V = V, minimise(team_problem(ob, active, lo, hi), V.reshape(-1), spec, lead).reshape(n, h)
    else:
        def best_response(i, W, sp):
            pb = _own_problem(ob, i, W, lo, hi)
            return minimise(pb, W[i], sp, prefix=causal_prefix(pb) if causal else None)

        def sweeper(sp: PlanSpec):
            def sweep(_, carry):
                V = carry[1]
                W = V
                if sp.solver == "jacobi":
                    W = jax.vmap(lambda i, W: best_response(i, W, sp), in_axes=(0, None))(jnp.arange(n), V)
                else:  # gauss_seidel: in index order, each on the newest plans
                    for i in range(n):
                        W = W.at[i].set(best_response(i, W, sp))
                return V, jnp.where(act, W, 0.0)
            return sweep

        def iterate(sp: PlanSpec, count: int, carry):
            # the nested iterations in a loop, not unrolled: one copy of the best responses to compile
            return sweeper(sp)(0, carry) if count == 1 else jax.lax.fori_loop(0, count, sweeper(sp), carry)

        later = spec.after_first() if iters > 1 else None
        if later is None:
            prev, V = iterate(spec, iters, (prev, V))
        else:  # the first iteration with every start, the later ones (from its plans) with their own settings
            prev, V = iterate(later, iters - 1, iterate(spec, 1, (prev, V)))
    residual = jnp.max(jnp.abs(V - prev), axis=1)

    def report(i):
        pb = _own_problem(ob, i, V, lo, hi)
        grad, hess = grad_hess(pb, V[i])
        e1 = jnp.zeros((h,), V.dtype).at[0].set(1.0)
        u_var = ldl_solve(hess, e1)[0]
        return value(pb, V[i]), u_var, jnp.sqrt(_sum(projected_gradient(pb, V[i], grad) ** 2, 0))

    efe, u_var, gnorm = jax.vmap(report)(jnp.arange(n))
    passive = ~jnp.asarray(active)
    u_var = jnp.where(passive, 0.0, u_var)
    gnorm = jnp.where(passive, 0.0, gnorm)
    return V, PlanInfo(efe=efe, u_var=u_var, grad_norm=gnorm, nested_residual=residual)


def shifted(plan: Array) -> Array:
    """The previous step's plan moved one step on (its last control repeated)."""
    return jnp.concatenate([plan[:, 1:], plan[:, -1:]], axis=1)


__all__ = ["CPU_COMPILE_OPTIONS", "SOLVERS",
           "Objective", "PlanInfo", "solve", "affine_regressors", "objective", "shifted", "team_problem"]
