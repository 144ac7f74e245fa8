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


def tally_start(lanes: int, n_out: int, n_in: int, info: dict, summary_fields: tuple[str, ...], dtype) -> Tally:
    """The totals before the first step of ``lanes`` episodes (``info``: the controller's info
    fields' shapes for one step of one episode)."""
    sums = {"goal_nll": jnp.zeros((lanes, n_out), dtype), "effort": jnp.zeros((lanes, n_in), dtype)}
    sums.update({f: jnp.zeros((lanes,) + tuple(info[f].shape), info[f].dtype) for f in summary_fields})
    return Tally(sums=sums, inside=jnp.zeros((lanes, n_out), jnp.int32), finite=jnp.ones((lanes,), bool))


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


#: Episodes added per iteration of the fold's loop (an unrolled sequential chain: fewer, longer iterations).
FOLD_BLOCK = 20


def record_widths(fields: dict[str, int]) -> list[tuple[str, int, int]]:
    """Where each per-step field sits in a record, and in the sums: (name, start of its values, width);
    in the sums its squares' sums follow all the values' sums, at the same offsets plus ``sum(widths)``."""
    out, lo = [], 0
    for name, w in fields.items():
        out.append((name, lo, w))
        lo += w
    return out


def record(step: Step, fields: dict) -> Array:
    """One step's per-step fields side by side, float64: (lanes, sum(widths)). Their squares are
    formed where they are added (:func:`_fold_local`), so the records are half the size."""
    return jnp.concatenate([f(step).astype(jnp.float64) for f in fields.values()], axis=-1)


def _fold_local(total: Array, buf: Array, valid: Array, n_cond: int, block: int) -> Array:
    """``total`` (steps, C, 2 W) plus the lanes of ``buf`` (steps, lanes, W) and their squares, episode
    after episode."""
    steps, lanes, k = buf.shape
    episodes = lanes // n_cond

    def add(first, count: int, t: Array) -> Array:
        lo = first * n_cond
        v = jax.lax.dynamic_slice(valid, (lo,), (count * n_cond,))
        part = jnp.where(v[None, :, None], jax.lax.dynamic_slice(buf, (0, lo, 0), (steps, count * n_cond, k)), 0.0)
        # the squares, rounded on their own: a multiply fused into the running addition would round once,
        # as a fused multiply-add (XLA's CPU backend forms them), where the sum of squares rounds twice
        both = jnp.concatenate([part, jax.lax.optimization_barrier(part * part)], axis=-1)
        for b in range(count):
            t = t + both[:, b * n_cond:(b + 1) * n_cond]
        return t

    whole, rest = divmod(episodes, block)
    if whole:
        total = jax.lax.fori_loop(0, whole, lambda i, t: add(i * block, block, t), total)
    if rest:
        total = add(jnp.asarray(whole * block), rest, total)
    return total


def fold_steps(total: Array, buf: Array, valid: Array, n_cond: int, block: int = FOLD_BLOCK, mesh=None) -> Array:
    """Add a chunk's per-step records to the run's per-step sums, episode after episode, on the device.

    Args:
      total: (steps, conditions, 2 W) float64: the sums and sums of squares so far (W = the record's
        width, :func:`record`).
      buf: (steps, lanes, W): the chunk's records; lane e * C + c is episode e under condition c.
      valid: (lanes,) bool: the lane is a real (not padding) episode that stayed finite.
      n_cond: C, the conditions of the group.
      mesh: the device mesh when the lanes are sharded over devices (axis ``episodes``).

    A loop adds ``block`` episodes per iteration, one after the other (XLA keeps the
    order of a chain of additions), then the remaining ones. Invalid lanes add exact
    zeros, which change no sum. With the lanes sharded, the devices take turns, in
    lane order: device d adds its own lanes to the sums device d - 1 passed on, and
    no record leaves its device.
    """
    if mesh is None:
        return _fold_local(total, buf, valid, n_cond, block)
    from jax.sharding import PartitionSpec as P

    def local(total, buf, valid):
        me = jax.lax.axis_index("episodes")

        def turn(d, total):  # device d adds its lanes; the sums go on to all (the others add exact zeros)
            mine = jax.lax.cond(me == d, lambda t: _fold_local(t, buf, valid, n_cond, block), lambda t: t, total)
            return jax.lax.psum(jnp.where(me == d, mine, 0.0), "episodes")

        return jax.lax.fori_loop(0, mesh.shape["episodes"], turn, total)

    return jax.shard_map(local, mesh=mesh, in_specs=(P(), P(None, "episodes", None), P("episodes")), out_specs=P(),
                         check_vma=False)(total, buf, valid)


def acc_start(n_cond: int, steps: int, widths: dict[str, int]) -> np.ndarray:
    """Empty per-step sums: (steps, conditions, 2 W) zeros, float64 (the sums of :func:`record`'s W
    values, then of their squares)."""
    return np.zeros((steps, n_cond, 2 * sum(widths.values())))


def acc_fields(total: np.ndarray, widths: dict[str, int]) -> dict:
    """The per-step sums by field: name -> (s1, s2), each (steps, conditions, width)."""
    half = sum(widths.values())
    return {name: (total[..., lo:lo + w], total[..., half + lo:half + lo + w])
            for name, lo, w in record_widths(widths)}


def acc_join(per_field: dict, widths: dict[str, int]) -> np.ndarray:
    """The inverse of :func:`acc_fields` (a saved chunk's sums back into one array)."""
    return np.concatenate([per_field[f][0] for f in widths] + [per_field[f][1] for f in widths], axis=-1)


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


__all__ = ["BASE_STEP_FIELDS", "Tally", "acc_start", "acc_fields", "acc_join", "episode_summaries", "fold_steps", "record", "record_widths", "step_fields",
           "tally_start",
           "tally_step"]
