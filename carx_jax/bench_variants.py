"""``carx-jax-bench --plants``, ``--optimizers``, ``--horizon`` and ``--horizon-target``: the engine's speed
on each plant, with each one-step optimiser, planning H steps ahead, and issue 10's target case.

Each case is a config composed as the command line composes it (``carx_jax.load_config``), run
twice in this process (the first call compiles, the second is warm) with the episodes per
condition given, and, for ``--plants``, once more in a new process from import to the last
chunk, compilation included and the persistent compilation cache off: the time a user waits
for ``carx-jax <overrides> output.figures=false``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import jax

from carx_jax import io

#: (label, overrides): every plant shipped, the ARX-EFE agents coupled and uncoupled
PLANTS = (
    ("msd (the paper's, 90 steps)", []),
    ("msd_chain of 3 (90 steps)", ["experiment=baselines_chain3", "conditions=[coupled,uncoupled]"]),
    ("double_pendulum (200 steps of 10 RK4 substeps)", ["experiment=double_pendulum",
                                                        "conditions=[coupled,uncoupled]"]),
    ("acrobot (200 steps of 10 RK4 substeps)", ["experiment=acrobot", "conditions=[coupled,uncoupled]"]),
)

#: (label, overrides): the one-step optimisers on the paper's experiment
OPTIMIZERS = (
    ("stationary (default: the grid's argmin from J's stationary points)", ["agent.optimizer=stationary"]),
    ("exact (the continuous minimiser)", ["agent.optimizer=exact"]),
    ("grid (all 999 points)", ["agent.optimizer=grid"]),
)


#: (label, overrides): planning H steps ahead (projected Newton, Jacobi, 3 nested iterations), the
#: one-step default for reference, and optax's adam at H = 5
HORIZONS = (
    ("H = 1, stationary (the default)", ["agent.optimizer=stationary"]),
    ("H = 1, exact", ["agent.optimizer=exact"]),
) + tuple(
    (f"H = {h}, newton, jacobi x 3", ["agent.optimizer=newton", f"agent.horizon={h}"]) for h in (1, 2, 3, 5, 10)
) + (
    ("H = 5, newton, gauss_seidel x 3", ["agent.optimizer=newton", "agent.horizon=5",
                                         "agent.nested.solver=gauss_seidel"]),
    ("H = 5, newton, team", ["agent.optimizer=newton", "agent.horizon=5", "agent.nested.solver=team"]),
    ("H = 5, newton, jacobi x 3, race [3, 2]", ["agent.optimizer=newton", "agent.horizon=5", "agent.opt.race=[3,2]"]),
    ("H = 5, newton, jacobi x 3, race [3, 2], line_search 3",
     ["agent.optimizer=newton", "agent.horizon=5", "agent.opt.race=[3,2]", "agent.opt.line_search=3"]),
    ("H = 5, optax adam (200 steps), jacobi x 3", ["agent.optimizer=optax", "agent.horizon=5"]),
)


#: the case of issue 10's speed target (20 000 episodes in under 60 s, compilation included): also
#: timed in a new process
HORIZON_TARGET = "H = 5, newton, jacobi x 3"
TARGET_EPISODES = 10_000  # per condition: the target's 20 000 episodes
TARGET_SECONDS = 60.0


def _config(overrides: list[str], episodes: int):
    import carx_jax

    cfg = carx_jax.load_config(list(overrides) + [f"episodes={episodes}", "output.figures=false"])
    return dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, progress="off", keep_trajectories=0))


def new_process(overrides: list[str], episodes: int) -> float:
    """Seconds of a new process composing ``overrides`` and running every condition (cache off)."""
    code = (
        "import dataclasses, sys, carx_jax; from carx_jax import montecarlo as mc\n"
        "from carx_jax.engine.process import enable_compile_cache\n"
        "enable_compile_cache('off')\n"
        f"cfg = carx_jax.load_config({list(overrides) + [f'episodes={episodes}', 'output.figures=false']!r})\n"
        "cfg = dataclasses.replace(cfg, mc=dataclasses.replace(cfg.mc, progress='off', keep_trajectories=0))\n"
        "mc.run(cfg)\n"
    )
    from carx_jax.bench import new_process_seconds

    return new_process_seconds(code)


def time_case(label: str, overrides: list[str], episodes: int, cold: bool) -> dict:
    from carx_jax.bench import first_and_warm

    cfg = _config(overrides, episodes)
    first, warm = first_and_warm(cfg)
    n = episodes * len(cfg.conditions)
    row = {"case": label, "overrides": overrides, "conditions": list(cfg.condition_names), "steps": cfg.steps,
           "episodes_per_condition": episodes, "first_call_s": first, "warm_s": warm,
           "episodes_per_s": n / warm, "episode_steps_per_s": n * cfg.steps / warm}
    if cold:
        row["new_process_s"] = new_process(overrides, episodes)
    print(f"  {label}: first call {first:6.2f} s, warm {warm:6.2f} s, {row['episodes_per_s']:9,.0f} episodes/s "
          f"({row['episode_steps_per_s'] / 1e6:.2f} M episode-steps/s)"
          + (f", new process {row['new_process_s']:.1f} s" if cold else ""), flush=True)
    return row


def _machine() -> dict:
    """What every file of these benchmarks says of the machine it ran on."""
    return {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "devices": len(jax.devices()),
            "jax": jax.__version__}


def run_target(episodes: int, out: pathlib.Path, extra: list[str] | None = None) -> dict:
    """Issue 10's target work, once, in a new process (import and compilation included, the
    compilation cache off): H = 5 Newton with Jacobi x 3, ``episodes`` per condition. Writes
    ``horizon_target.json``; with ``extra`` overrides (an opt-in speed setting, say) the same work
    with them, judged against the same target and written to ``horizon_target_variant.json``, so the
    defaults' file is kept."""
    extra = list(extra or [])
    overrides = list(dict(HORIZONS)[HORIZON_TARGET]) + extra
    cfg = _config(overrides, episodes)  # composed here too: a bad override fails before the long run
    n = episodes * len(cfg.conditions)
    print(f"carx-jax-bench --horizon-target on {jax.devices()[0]} ({os.cpu_count()} cores): {HORIZON_TARGET}, "
          f"{n} episodes in a new process (carx-jax {' '.join(overrides)} episodes={episodes} "
          "output.figures=false mc.compile_cache=off)", flush=True)
    seconds = new_process(list(overrides), episodes)
    case = HORIZON_TARGET + (f", {' '.join(extra)}" if extra else "")
    row = {"case": case, "overrides": overrides, "conditions": list(cfg.condition_names),
           "steps": cfg.steps, "episodes_per_condition": episodes, "new_process_s": seconds,
           "episodes_per_s": n / seconds, "target_s": TARGET_SECONDS if episodes == TARGET_EPISODES else None}
    if row["target_s"] is None:
        verdict = f"(the target is for {TARGET_EPISODES} episodes per condition)"
    else:
        verdict = (f"target under {TARGET_SECONDS:.0f} s: "
                   + ("met" if seconds < TARGET_SECONDS else f"not met, {seconds / TARGET_SECONDS:.1f}x over"))
    print(f"  {n} episodes in {seconds:.1f} s, {n / seconds:,.0f} episodes/s; {verdict}", flush=True)
    result = {**_machine(), "horizon_target": row}
    name = "horizon_target_variant.json" if extra else "horizon_target.json"
    io.write_json(out / name, json.loads(json.dumps(result)))
    print(f"wrote {out / name}")
    return result


def run(kind: str, episodes: int, out: pathlib.Path) -> dict:
    cases = {"plants": PLANTS, "optimizers": OPTIMIZERS, "horizon": HORIZONS}[kind]
    print(f"carx-jax-bench --{kind} on {jax.devices()[0]} ({os.cpu_count()} cores, {len(jax.devices())} devices), "
          f"{episodes} episodes per condition", flush=True)
    rows = [time_case(label, list(over), episodes, cold=kind == "plants" or label == HORIZON_TARGET)
            for label, over in cases]
    if kind in ("optimizers", "horizon"):
        base = rows[0]["episodes_per_s"]
        for r in rows:
            r["throughput_vs_stationary"] = r["episodes_per_s"] / base
    result = {**_machine(), kind: rows}
    io.write_json(out / f"{kind}.json", json.loads(json.dumps(result)))
    print(f"wrote {out / f'{kind}.json'}")
    return result
