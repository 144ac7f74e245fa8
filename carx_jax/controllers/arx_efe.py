"""The paper's ARX-EFE agents as one controller: a group of scalar agents, one per output.

Agent i learns an ARX model of output i by exact Normal-Gamma filtering
(:mod:`carx_jax.agent.belief`) and picks its control by minimising the expected
free energy over a control grid (:mod:`carx_jax.agent.efe`). Coupled (CARX-EFE)
agents also keep the other agents' past outputs in their regressors
(:mod:`carx_jax.agent.memory`). One step, for every agent at once:

  1. ``y`` (y_k) is the reading;
  2. x = regressor of the memories *before* y_k enters them;
  3. the surprise of y_k under the belief before the update;
  4. the Normal-Gamma update with (x, y_k);
  5. y_k enters the output memory; u_k minimises J over the grid, and the
     one-step prediction of y_{k+1} and J(u_k) are recorded.

Coupled and uncoupled agents share one program: the program always has the
coupled regressor layout, and an uncoupled agent's other-agent slots are held at
exactly 0 by its feature mask (a traced param), so their coefficients keep the
prior to the bit and every other number is the uncoupled model's. Planning agents
(``agent.optimizer`` newton or optax) are the exception: coupled ones run
``agent.nested.iters`` nested iterations per step and separate ones a single best
response, so the two compile as two programs (the flag is in the layout). The coupling
topology (``agent.coupling``: every other agent, the neighbours i - 1 and i + 1,
or none) and the other agents' controls (``agent.memory_other_u``) are the same
kind of mask.

An output without a motor (``drives[i]`` None: the acrobot's shoulder angle) has a
**passive** agent: it learns and predicts its output like the others (its
surprise is scored), has no control slots of its own, and never acts; its
prediction and J are those of u = 0. Inputs no agent drives get 0.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from carx_jax import agent, checks, controllers, linalg
from carx_jax.agent import belief, memory, optimise, plan
from carx_jax.types import Array

NAME = "arx_efe"
EFE_FORMS = ("paper", "legacy")
COUPLINGS = ("full", "neighbours", "none")
GRID_SEARCHES = ("full", "stationary")
OPTIMIZERS = ("stationary", "grid", "exact") + optimise.OPTIMIZERS
ONE_STEP = ("stationary", "grid", "exact")  # the optimisers of the one-step objective (H = 1 only)


@dataclasses.dataclass(frozen=True)
class EFETerms:
    """Which terms of the expected free energy (paper's final EFE equation) are on."""

    goal: bool = True
    variance: bool = True
    info_gain: bool = True
    control_prior: bool = True

    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self) if getattr(self, f.name))


#: Newton iterations when agent.opt.steps is not given
NEWTON_STEPS = 10


@dataclasses.dataclass(frozen=True)
class OptConfig:
    """The iterative optimisers of the horizon-H plan (``agent.optimizer`` newton or optax).

    ``steps``: Newton iterations or optax steps (None: 10 for newton, 200 for optax's adam and sgd,
    40 for its lbfgs).
    ``restarts``: how many of the start plans (the previous plan shifted by one step, then the
    constant plans u_min/2, 0, u_max/2, u_min, u_max) are optimised; the lowest J wins.
    ``method``/``learning_rate``: the optax optimiser (the rate decays geometrically to 1e-4 of
    this over the steps; lbfgs takes its own steps). ``constraint``: the limits by projection
    or by a log barrier whose weight falls from ``barrier[0]`` to ``barrier[1]`` (optax).
    ``line_search`` (newton): the step sizes 1, 1/2, ..., 2^-(line_search - 1), and 0, scored in
    each iteration. ``race`` (newton): [k, m] with k > 0: every start runs k iterations and the m
    with the lowest J run the rest; [0, 0] runs every start all the way. Both trade accuracy for
    speed (docs/planning.md#speed); the defaults are the planner as it was measured and committed.
    """

    steps: int | None = None
    restarts: int = 6
    method: str = "adam"
    learning_rate: float = 0.05
    constraint: str = "project"
    barrier: tuple[float, ...] = (1e-2, 1e-10)
    line_search: int = optimise.LINE_SEARCH
    race: tuple[int, ...] = (0, 0)

    def __post_init__(self):
        if self.steps is not None:
            checks.int_at_least("agent.opt.steps", self.steps, 1)
        checks.int_between("agent.opt.restarts", self.restarts, 1, len(optimise.START_NAMES))
        checks.int_between("agent.opt.line_search", self.line_search, 1, 30)
        if len(self.race) != 2:
            raise checks.ConfigError("agent.opt.race", list(self.race), "must be [iterations every start runs, starts "
                                     "that run the rest], or [0, 0] (off)")
        if tuple(self.race) != (0, 0):
            newton_steps = NEWTON_STEPS if self.steps is None else self.steps
            if not 0 < self.race[0] < newton_steps:
                raise checks.ConfigError("agent.opt.race", list(self.race), f"the first entry must be an integer "
                                         f">= 1 and < agent.opt.steps ({newton_steps}), or the race [0, 0] (off)")
            if not 1 <= self.race[1] <= self.restarts:
                raise checks.ConfigError("agent.opt.race", list(self.race), f"the second entry must be an integer "
                                         f">= 1 and <= agent.opt.restarts ({self.restarts})")
        checks.choice("agent.opt.method", self.method, optimise.METHODS)
        checks.positive("agent.opt.learning_rate", self.learning_rate)
        checks.choice("agent.opt.constraint", self.constraint, optimise.CONSTRAINTS)
        checks.length("agent.opt.barrier", self.barrier, 2, "[initial weight, final weight]")
        checks.each("agent.opt.barrier", self.barrier, checks.positive)
        if not self.barrier[1] <= self.barrier[0]:
            raise checks.ConfigError("agent.opt.barrier", list(self.barrier), "the final weight must not exceed the "
                                     "initial one")


@dataclasses.dataclass(frozen=True)
class NestedConfig:
    """How coupled planning agents settle each other's plans (``agent.horizon`` > 1 or an iterative
    optimiser): ``jacobi`` (all best-respond to the previous iteration's plans), ``gauss_seidel``
    (in index order, each on the newest plans) or ``team`` (one minimisation of the summed J over
    every plan); ``iters`` iterations of jacobi or gauss_seidel. ``restarts`` and ``steps`` (default:
    ``agent.opt``'s) set the best responses of the iterations after the first, which start from the
    previous iteration's plan (then the other starts, up to ``restarts``) and run no race."""

    solver: str = "jacobi"
    iters: int = 3
    restarts: int | None = None
    steps: int | None = None

    def __post_init__(self):
        checks.choice("agent.nested.solver", self.solver, plan.SOLVERS)
        checks.int_at_least("agent.nested.iters", self.iters, 1)
        if self.restarts is not None:
            checks.int_between("agent.nested.restarts", self.restarts, 1, len(optimise.START_NAMES))
        if self.steps is not None:
            checks.int_at_least("agent.nested.steps", self.steps, 1)
        for field in ("restarts", "steps"):
            if getattr(self, field) is not None and self.solver == "team":
                raise checks.ConfigError(f"agent.nested.{field}", getattr(self, field),
                                         "applies to jacobi and gauss_seidel only (team has no nested iterations); "
                                         "leave it null")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """ARX-EFE agents (one per output); ``coupled=True`` is CARX-EFE.

    ``goal_mean``/``goal_var`` are the agents' goal prior; the run's ``agent`` section
    also holds the task's goal, against which every condition is scored.
    """

    coupled: bool = True
    coupling: str = "full"
    efe_form: str = "paper"
    memory_y: int = 2
    memory_u: int = 2
    memory_other_y: int = 2
    memory_other_u: int = 0
    alpha0: float = 2.0
    beta0: float = 3.0
    lambda0: float = 1.0
    eta: float = 1e-3
    goal_mean: tuple[float, ...] = (1.0, 2.0)
    goal_var: tuple[float, ...] = (1.0, 1.0)
    n_grid: int = 999
    grid_search: str = "stationary"
    optimizer: str = "stationary"
    horizon: int = 1
    opt: OptConfig = dataclasses.field(default_factory=OptConfig)
    nested: NestedConfig = dataclasses.field(default_factory=NestedConfig)
    efe_terms: EFETerms = dataclasses.field(default_factory=EFETerms)

    def __post_init__(self):
        checks.choice("agent.efe_form", self.efe_form, EFE_FORMS)
        checks.int_at_least("agent.memory_y", self.memory_y, 0)
        # The current control must be a regressor, or the EFE could not depend on it.
        checks.int_at_least("agent.memory_u", self.memory_u, 1)
        checks.int_at_least("agent.memory_other_y", self.memory_other_y, 0)
        checks.choice("agent.coupling", self.coupling, COUPLINGS)
        checks.int_at_least("agent.memory_other_u", self.memory_other_u, 0)
        checks.positive("agent.alpha0", self.alpha0)
        if not self.alpha0 > 1:
            # beta/(alpha-1) is the predictive variance scale; it needs alpha > 1.
            raise checks.ConfigError("agent.alpha0", self.alpha0, "must be > 1 (the EFE uses beta/(alpha-1))")
        checks.positive("agent.beta0", self.beta0)
        checks.positive("agent.lambda0", self.lambda0)
        checks.nonneg("agent.eta", self.eta)
        checks.each("agent.goal_mean", self.goal_mean, checks.finite)
        checks.each("agent.goal_var", self.goal_var, checks.positive)
        checks.int_at_least("agent.n_grid", self.n_grid, 2)
        checks.choice("agent.grid_search", self.grid_search, GRID_SEARCHES)
        checks.choice("agent.optimizer", self.optimizer, OPTIMIZERS)
        checks.int_at_least("agent.horizon", self.horizon, 1)
        if self.horizon > 1 and self.optimizer in ONE_STEP:
            raise checks.ConfigError("agent.optimizer", self.optimizer, f"plans one step only; with agent.horizon = "
                                     f"{self.horizon} use one of {', '.join(optimise.OPTIMIZERS)}")
        newton_only = {"agent.opt.line_search": self.opt.line_search != optimise.LINE_SEARCH,
                       "agent.opt.race": tuple(self.opt.race) != (0, 0)}
        for field, changed in newton_only.items():
            if changed and self.optimizer != "newton":
                value = getattr(self.opt, field.rsplit(".", 1)[1])
                raise checks.ConfigError(field, list(value) if isinstance(value, tuple) else value,
                                         f"applies to agent.optimizer = newton only (it is {self.optimizer})")
        if self.optimizer == "exact" and self.grid_search == "full":
            raise checks.ConfigError("agent.grid_search", self.grid_search,
                                     "must be stationary with agent.optimizer = exact (which uses no grid)")
        if not self.efe_terms.names():
            raise checks.ConfigError(
                "agent.efe_terms",
                dataclasses.asdict(self.efe_terms),
                "must turn on at least one term (with none, every control has the same EFE and the agent always "
                "takes u_min)",
            )


    @property
    def planning(self) -> bool:
        """Whether the agents plan with an iterative optimiser (:mod:`carx_jax.agent.plan`)."""
        return self.optimizer in optimise.OPTIMIZERS

    def plan_spec(self) -> optimise.PlanSpec:
        """The planner's static settings."""
        default = NEWTON_STEPS if self.optimizer == "newton" else (40 if self.opt.method == "lbfgs" else 200)
        steps = self.opt.steps if self.opt.steps is not None else default
        return optimise.PlanSpec(horizon=self.horizon, optimizer=self.optimizer, steps=steps,
                                 restarts=self.opt.restarts, solver=self.nested.solver, iters=self.nested.iters,
                                 method=self.opt.method, learning_rate=self.opt.learning_rate,
                                 constraint=self.opt.constraint, barrier=tuple(self.opt.barrier),
                                 line_search=self.opt.line_search, race=tuple(self.opt.race),
                                 later=(self.nested.restarts or 0, self.nested.steps or 0))

    @property
    def search(self) -> str:
        """How :func:`carx_jax.agent.efe.act` picks u: full (the whole grid), stationary (the grid
        points beside J's stationary points: the same choice) or exact (no grid)."""
        if self.optimizer == "exact":
            return "exact"
        return "full" if self.optimizer == "grid" else self.grid_search  # (the planners take no grid)

    @property
    def topology(self) -> str:
        """The coupling in effect: ``coupling``, or none when ``coupled`` is false (an uncoupled
        condition stays uncoupled whatever the run's ``agent.coupling``; ``memory_other_y`` and
        ``memory_other_u`` then go unused)."""
        return self.coupling if self.coupled else "none"

    def sees(self, n_agents: int) -> np.ndarray:
        """(agents, agents) bool: agent i keeps agent j's memories (the diagonal is False)."""
        i, j = np.indices((n_agents, n_agents))
        if self.topology == "full":
            return i != j
        if self.topology == "neighbours":
            return np.abs(i - j) == 1
        return np.zeros((n_agents, n_agents), bool)


class Params(NamedTuple):
    """Traced settings: the agents' numbers, the surprise's normaliser table and the feature mask.

    ``log_norm[k]`` is ln Gamma(alpha_k + 1/2) - ln Gamma(alpha_k) with alpha_k = alpha0 + k/2,
    the filter's alpha when scoring reading k + 1 (the same in every episode; a host
    table keeps the surprise free of XLA's lgamma round-off). ``features`` (agents, D)
    bool: the regressor slots an agent uses; the others are held at exactly 0.
    """

    agent: agent.AgentParams
    log_norm: Array  # (steps,)
    features: Array  # (agents, D)


class State(NamedTuple):
    beliefs: belief.NormalGamma  # stacked over agents
    mem: memory.Memory
    k: Array  # int32: readings taken so far (indexes log_norm)
    plan: Array  # (agents, H): the last plans (the planner's warm start; zeros for the one-step agents)


class Info(NamedTuple):
    """Per step and agent: the one-step prediction of the next reading, the surprise of this
    one, and the expected free energy of the chosen control."""

    pred_mean: Array  # mu' x(u_k), the updated belief
    pred_var: Array  # beta/(alpha-1) (x(u_k)' Lambda^-1 x(u_k) + 1)
    surprise: Array  # -log Student-t(y_k) under the belief before the update
    efe: Array  # J(u_k)


class PlanStepInfo(NamedTuple):
    """:class:`Info` of planning agents, plus the planner's diagnostics (:class:`plan.PlanInfo`):
    ``efe`` is then the horizon-H J of the plan."""

    pred_mean: Array
    pred_var: Array
    surprise: Array
    efe: Array
    u_var: Array  # the Laplace variance of u_k: (Hessian of J over the own plan)^-1 [0, 0] (negative: not convex)
    grad_norm: Array  # the final projected-gradient norm of the own plan
    nested_residual: Array  # the last nested iteration's largest plan change


def spec_of(settings: AgentConfig, n_agents: int, u_limits: tuple[float, float], *, coupled: bool) -> agent.AgentSpec:
    """The static spec of an agent group with the given regressor layout."""
    mem = memory.MemorySpec(n_agents=n_agents, memory_y=settings.memory_y, memory_u=settings.memory_u,
                            memory_other_y=settings.memory_other_y, coupled=coupled,
                            memory_other_u=settings.memory_other_u)
    return agent.AgentSpec(memory=mem, n_grid=settings.n_grid, efe_form=settings.efe_form,
                           terms=settings.efe_terms.names(), grid_search=settings.search, u_limits=u_limits)


def feature_mask(settings: AgentConfig, n_agents: int, active=None) -> np.ndarray:
    """(agents, D) bool over the coupled layout: the slots an agent of ``settings`` uses; ``active``
    (agents,) bool: which agents have a motor (default: all)."""
    layout = spec_of(settings, n_agents, (-1.0, 1.0), coupled=True).memory
    return layout.features(settings.sees(n_agents), active)


def _limits(ctx: controllers.Context) -> tuple[float, float]:
    sig = ctx.signals
    driven = [d for d in sig.drives if d is not None]
    if not driven:
        raise checks.ConfigError(ctx.where, NAME, "the plant's outputs have no motor at all: nothing to control")
    if len(set(driven)) != len(driven):
        raise checks.ConfigError(ctx.where, NAME, f"needs a different input for every output (drives: "
                                 f"{list(sig.drives)})")
    lo, hi = {sig.u_min[d] for d in driven}, {sig.u_max[d] for d in driven}
    if len(lo) != 1 or len(hi) != 1:
        raise checks.ConfigError(ctx.where, NAME, "needs the same control limits on every driven input (one grid)")
    return float(lo.pop()), float(hi.pop())


def build(settings: AgentConfig, ctx: controllers.Context) -> controllers.Controller:
    """The controller of ``settings`` for the plant and run of ``ctx``."""
    n = ctx.signals.n_outputs
    checks.length("agent.goal_mean", settings.goal_mean, n, f"agent ({n}, one per plant output)")
    checks.length("agent.goal_var", settings.goal_var, n, f"agent ({n}, one per plant output)")
    spec = spec_of(settings, n, _limits(ctx), coupled=True)
    mspec = spec.memory
    dtype = jnp.dtype(ctx.dtype)
    drives = ctx.signals.drives
    active = np.asarray([d is not None for d in drives])
    passive = not active.all()
    identity = list(drives) == list(range(ctx.signals.n_inputs))  # agent i drives input i, every input driven
    n_inputs = ctx.signals.n_inputs
    acting = np.flatnonzero(active)
    targets = np.asarray([drives[i] for i in acting], dtype=np.int64)
    hold_others = mspec.memory_other_u > 0
    j = mspec.control_index
    table = [belief.student_t_log_norm(settings.alpha0 + 0.5 * k) for k in range(ctx.steps)]
    params = Params(  # host arrays: building a controller (and checking a config) runs nothing on a device
        agent=agent.make_params(settings, dtype),
        log_norm=np.asarray(table, dtype=dtype),
        features=feature_mask(settings, n, active),
    )

    planning = settings.planning
    pspec = settings.plan_spec()
    horizon = settings.horizon if planning else 1
    # the nested iterations a best response runs: spec.iters for coupled agents, one for separate ones
    # (their fixed point). It decides the program, so it is in the layout: an uncoupled condition beside
    # a coupled one runs its own program, with the numbers it has alone
    coupled = settings.topology != "none"
    nested = (coupled if pspec.solver != "team" else None) if planning else None
    own = mspec.own_features()

    def init(params: Params, y0: Array) -> State:
        return State(beliefs=agent.init(spec, params.agent), mem=memory.init(mspec, y0.dtype),
                     k=jnp.zeros((), jnp.int32), plan=jnp.zeros((n, horizon), y0.dtype))

    def regressors(params: Params, mem: memory.Memory) -> Array:
        x = memory.regressors(mspec, mem)
        return jnp.where(params.features, x, jnp.zeros_like(x))

    def rollout(params: Params, beliefs, yhist: Array, uhist: Array, V: Array) -> Array:
        """Every agent's regressors phi_t (N, H, D) of the plans V (N, H): the output memories
        rolled forward with the predicted means, the control memories with the plans."""
        xs, yh, ph = [], yhist, uhist
        for t in range(horizon):
            ph = memory.push(ph, V[:, t])
            x = regressors(params, memory.Memory(yh, ph))
            if hold_others:  # at t = 1 the others hold their last control (they choose at once)
                view = memory.push(uhist, uhist[:, 0]) if t == 0 else ph
                x = jnp.where(own, x, regressors(params, memory.Memory(yh, view)))
            xs.append(x)
            yh = memory.push(yh, jax.vmap(linalg.dot)(beliefs.mean, x))
        return jnp.stack(xs, axis=1)

    def plan_step(params: Params, state: State, beliefs, yhist: Array):
        p = params.agent
        x0, G = plan.affine_regressors(lambda V: rollout(params, beliefs, yhist, state.mem.uhist, V), n, horizon,
                                       yhist.dtype)
        ob = plan.objective(beliefs, x0, G, p.goal_mean, p.goal_var, jnp.broadcast_to(p.eta, p.goal_mean.shape),
                            form=settings.efe_form, terms=settings.efe_terms.names(), forward=belief.forward)
        V, pinfo = plan.solve(ob, plan.shifted(state.plan), pspec, active, spec.u_limits, coupled=coupled,
                              causal=True)
        vec = V.reshape(-1)
        x1 = x0[:, 0] + linalg.apply(G[:, 0], vec)  # the regressors of the applied controls
        z = ob.f[:, 0] + linalg.apply(ob.F[:, 0], vec)
        pred_var = beliefs.beta / (beliefs.alpha - 1.0) * (linalg.sum_axis(z * z, -1) + 1.0)
        return V, jax.vmap(linalg.dot)(beliefs.mean, x1), pred_var, pinfo

    def step(params: Params, state: State, y: Array, key=None) -> tuple[State, Array, Info]:
        zeros = jnp.zeros_like(y)
        x = regressors(params, state.mem)
        beliefs, surprise = agent.update(state.beliefs, x, y, jnp.asarray(params.log_norm)[state.k])
        yhist = memory.push(state.mem.yhist, y)
        if planning:
            V, pred_mean, pred_var, pinfo = plan_step(params, state, beliefs, yhist)
            u = V[:, 0]
            nxt = State(beliefs=beliefs, mem=memory.Memory(yhist, memory.push(state.mem.uhist, u)), k=state.k + 1,
                        plan=V)
            u_in = u if identity else jnp.zeros((n_inputs,), u.dtype).at[targets].set(u[acting])
            return nxt, u_in, PlanStepInfo(pred_mean=pred_mean, pred_var=pred_var, surprise=surprise, efe=pinfo.efe,
                                           u_var=pinfo.u_var, grad_norm=pinfo.grad_norm,
                                           nested_residual=pinfo.nested_residual)
        if hold_others:  # the others' current-control slots hold their last control; the own one is 0
            x0 = regressors(params, memory.Memory(yhist, memory.push(state.mem.uhist, state.mem.uhist[:, 0])))
            x0 = x0.at[:, j].set(0.0)
        else:
            x0 = regressors(params, memory.Memory(yhist, memory.push(state.mem.uhist, zeros)))
        u, act = agent.act(spec, params.agent, beliefs, x0)
        pred_mean, pred_var, efe_u = act.pred_mean, act.pred_var, act.efe
        if passive:  # a passive agent never acts: its prediction and J are those of u = 0
            at_zero = agent.evaluate(spec, params.agent, beliefs, x0, jnp.zeros_like(u))
            u = jnp.where(active, u, zeros)
            pred_mean, pred_var, efe_u = (jnp.where(active, a, b) for a, b in zip(
                (pred_mean, pred_var, efe_u), at_zero))
        nxt = State(beliefs=beliefs, mem=memory.Memory(yhist, memory.push(state.mem.uhist, u)), k=state.k + 1,
                    plan=state.plan)
        u_in = u if identity else jnp.zeros((n_inputs,), u.dtype).at[targets].set(u[acting])
        return nxt, u_in, Info(pred_mean=pred_mean, pred_var=pred_var, surprise=surprise, efe=efe_u)

    field = jax.ShapeDtypeStruct((n,), dtype)
    return controllers.Controller(name=NAME, init=init, step=step, params=params,
                                  layout=(spec, ctx.steps, ctx.dtype, tuple(drives), n_inputs,
                                          pspec if planning else None, nested),
                                  summary_fields=("surprise",),
                                  info={f: field for f in (PlanStepInfo if planning else Info)._fields},
                                  compile_options=plan.CPU_COMPILE_OPTIONS if planning else ())


def _chunk_size(settings: AgentConfig) -> int:
    """Episodes per chunk under ``mc.chunk_size: auto``: 2 000 for the one-step agents; when planning,
    1 000 up to H = 2 and 250 from H = 3 on (a longer plan's Newton iterations work on more numbers per
    episode, and smaller chunks keep them in the cache). Measured fastest on a 2-core CPU, 2026-12-18:
    the timings are in docs/benchmark.md (the one-step agents) and docs/planning.md (Speed)."""
    if not settings.planning:
        return 2000
    return controllers.DEFAULT_CHUNK if settings.horizon <= 2 else 250


controllers.register(NAME, AgentConfig, build, section="agent", chunk_size=_chunk_size)
