"""What is kept of every episode: per-episode totals in the time scan, per-step sums on the device.

* :class:`Tally` is carried through the time scan beside each episode: sums in
  step order (``0 + x_1 + x_2 + ...``) of the goal NLL, of u^2 (the control
  effort) and of the controller's summarised fields, the run of steps inside the
  settling band, and whether every recorded value was finite.
* :func:`fold_steps` adds a chunk's per-step fields into the run's per-step sums
  and sums of squares, one episode after the other in episode order, on the
  device: the same additions in the same order whatever the chunking, and host
  memory that does not grow with chunk x steps. Diverged and padded episodes add
  exact zeros.
* :func:`episode_summaries` turns a chunk's tallies into the per-episode metrics
  (host).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax.episode import Step
from carx_jax.types import Array

#: Per-step fields every condition has: name -> how to read it off a Step.
BASE_STEP_FIELDS = {"goal_nll": lambda s: s.goal_nll, "position": lambda s: s.z, "control": lambda s: s.u}


def step_fields(summary_fields: tuple[str, ...]) -> dict[str, Any]:
    """The per-step fields summed over episodes: the controller's summarised fields, then the base ones."""
    own = {f: (lambda s, f=f: getattr(s.info, f)) for f in summary_fields}
    return {**own, **BASE_STEP_FIELDS}


class Tally(NamedTuple):
    """Per-episode running totals, carried through the time scan beside the episode."""

    sums: dict  # name -> (width,) sum over the steps so far, in order: goal_nll, effort, summarised fields
    inside: Array  # (outputs,) int32: steps since the last one outside the settling band
    finite: Array  # () bool: every value recorded so far is finite


def tally_start(step_shapes: Step, summary_fields: tuple[str, ...]) -> Tally:
    """The totals before the first step; ``step_shapes`` is a Step (arrays or shape structs)
    shaped like one step of a batch, (lanes, width) per field."""
    names = {"goal_nll": step_shapes.goal_nll, "effort": step_shapes.u}
    names.update({f: getattr(step_shapes.info, f) for f in summary_fields})
    return Tally(sums={k: jnp.zeros(v.shape, v.dtype) for k, v in names.items()},
                 inside=jnp.zeros(step_shapes.y.shape, jnp.int32), finite=jnp.ones(step_shapes.y.shape[:-1], bool))


def tally_step(tally: Tally, out: Step, goal_mean: Array, settle_tol: Array, summary_fields: tuple[str, ...]) -> Tally:
    """Add one step of one episode."""
    inside = jnp.abs(out.y - goal_mean) < settle_tol
    finite = tally.finite & jnp.all(jnp.stack([jnp.all(jnp.isfinite(f)) for f in jax.tree.leaves(out)]))
    add = {"goal_nll": out.goal_nll, "effort": out.u * out.u}
    add.update({f: getattr(out.info, f) for f in summary_fields})
    return Tally(
        sums={k: tally.sums[k] + add[k] for k in tally.sums},
        inside=jnp.where(inside, tally.inside + 1, 0),
        finite=finite,
    )


def fold_steps(acc: dict, fields: dict, valid: Array, n_cond: int, lanes_sharding=None) -> dict:
    """Add a chunk's per-step fields to ``acc``, episode after episode, on the device.

    Args:
      acc: field -> (s1, s2), each (conditions, steps, width) float64: the sums so far.
      fields: field -> (steps, lanes, width): lane e * C + c is episode e under condition c.
      valid: (lanes,) bool: the lane is a real (not padding) episode that stayed finite.
      n_cond: C, the conditions of the group.

    The squares are formed before the loop (a multiply fused into the running
    addition would round once, as a fused multiply-add, where the sequential sum of
    squares rounds twice).
    """
    lanes = valid.shape[0]
    episodes = lanes // n_cond
    masked = {}
    for name, x in fields.items():
        m = jnp.where(valid[None, :, None], x.astype(jnp.float64), 0.0)
        if lanes_sharding is not None:
            m = jax.lax.with_sharding_constraint(m, lanes_sharding)
        masked[name] = (m, m * m)

    def body(e, acc):
        out = {}
        for name, (s1, s2) in acc.items():
            m, sq = masked[name]
            size = (m.shape[0], n_cond, m.shape[2])
            part = lambda a: jnp.moveaxis(jax.lax.dynamic_slice(a, (0, e * n_cond, 0), size), 1, 0)  # noqa: E731
            out[name] = (s1 + part(m), s2 + part(sq))
        return out

    return jax.lax.fori_loop(0, episodes, body, acc)


def acc_start(n_cond: int, steps: int, widths: dict[str, int]) -> dict:
    """Empty per-step sums: field -> (s1, s2) zeros (conditions, steps, width), float64."""
    return {f: (np.zeros((n_cond, steps, w)), np.zeros((n_cond, steps, w))) for f, w in widths.items()}


def episode_summaries(tally: Tally, final_z, final_u, steps: int, goal_mean, drives, summary_fields) -> dict:
    """Per-episode metrics (host) from the tallies and the last step's outputs and controls.

    ``settle_step`` is the 1-based step k from which |y_j - m*| < tol for every j >= k
    (-1 when the last reading is outside the tolerance); ``finite`` is False when any
    recorded value is not finite (a diverged episode). Means are sum * (1/steps), in the
    run's dtype. Control metrics are per agent: the input it drives (NaN for a passive agent).
    """
    goal = np.asarray(tally.sums["goal_nll"])
    dtype = goal.dtype
    per_step = dtype.type(1) / dtype.type(steps)
    inside = np.asarray(tally.inside)
    z = np.array(final_z)
    u = np.array(final_u)
    effort = np.asarray(tally.sums["effort"]) * per_step

    def by_agent(a):
        cols = [a[:, d] if d is not None else np.full(a.shape[0], np.nan, a.dtype) for d in drives]
        return np.stack(cols, axis=1) if cols else a[:, :0]

    identity = list(drives) == list(range(u.shape[1]))
    with np.errstate(invalid="ignore", over="ignore"):
        out = {f"mean_{f}": np.asarray(tally.sums[f]) * per_step for f in summary_fields}
        out.update({
            "mean_goal_nll": goal * per_step,
            "final_position": z,
            "final_error": np.abs(z - np.asarray(goal_mean, dtype)),
            "final_control": u if identity else by_agent(u),
            "control_effort": effort if identity else by_agent(effort),
            "settle_step": np.where(inside > 0, steps - inside + 1, -1).astype(np.int32),
            "finite": np.array(tally.finite),
        })
    return out


__all__ = ["BASE_STEP_FIELDS", "Tally", "acc_start", "episode_summaries", "fold_steps", "step_fields", "tally_start",
           "tally_step"]
