"""``carx-jax-bench --peer``: the engine beside the Numba per-episode loops of :mod:`carx_jax.peer`.

Checks each peer variant against the engine (the same controls, or it stops), then times the
engine and the peers one after the other in this process, and the exact peer's cold call in a
new process with an empty Numba cache; writes ``peer.json``.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import time

import jax
import numpy as np

import carx_jax
from carx_jax import io, montecarlo
from carx_jax.bench import _cfg


def _peer_noise(cfg) -> np.ndarray:
    """The engine's observation noise of episodes 0..cfg.episodes-1 (what montecarlo.run draws)."""
    return np.asarray(carx_jax.episode_noise(cfg.seed, np.arange(cfg.episodes), cfg.steps, cfg.n_agents, cfg.dtype))


def check_peer(episodes: int = 8, variant: str = "exact") -> dict:
    """The Numba peer (kernel ``variant``) against the engine's rollout on ``episodes`` episodes of each
    condition: the same controls at every step (RuntimeError otherwise) and the largest differences of y
    and the surprise."""
    from carx_jax import episode, peer

    cfg = _cfg(episodes)
    noise = _peer_noise(cfg)
    out = {"episodes_per_condition": episodes, "steps": cfg.steps}
    for name in cfg.condition_names:
        got = peer.rollout_condition(cfg, name, noise, variant)
        want = episode.rollout_condition(cfg, name, noise)
        differ = int(np.sum(got["u"] != want["u"]))
        if differ:
            raise RuntimeError(f"carx_jax.peer (variant {variant!r}) chose other controls than the engine in "
                               f"condition {name!r}: {differ} of {got['u'].size} (episode, step, agent) "
                               "controls differ")
        out[name] = {"controls_compared": int(got["u"].size), "controls_differ": differ,
                     **{f"max_abs_diff_{f}": float(np.max(np.abs(got[f] - want[f]))) for f in ("y", "surprise")}}
    return out


def time_engine_warm(episodes: int, repeats: int = 3) -> dict:
    """The engine warm (:func:`carx_jax.montecarlo.run`, both conditions, noise drawn inside): best of ``repeats``."""
    cfg = _cfg(episodes)
    t0 = time.perf_counter()
    montecarlo.run(cfg)  # compiles (or finds this shape compiled)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        montecarlo.run(cfg)
        runs.append(time.perf_counter() - t0)
    total = episodes * len(cfg.conditions)
    return {"episodes_per_condition": episodes, "first_call_s": first, "warm_s": runs, "best_s": min(runs),
            "episodes_per_s": total / min(runs)}


def time_peer(episodes: int, repeats: int = 3, variant: str = "exact") -> dict:
    """The peer (kernel ``variant``) warm (compiled, or loaded from Numba's disk cache, by a small first call), both
    conditions on the engine's noise: best of ``repeats``, with and without drawing the noise."""
    from carx_jax import peer

    cfg = _cfg(episodes)
    problems = {name: peer.problem(cfg, name) for name in cfg.condition_names}
    _peer_noise(cfg)  # compiles the draw for this shape
    t0 = time.perf_counter()
    noise = _peer_noise(cfg)
    noise_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for prob in problems.values():
        peer.run_problem(prob, noise[:2], variant)  # compiles, or loads the kernels from Numba's cache
    load_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for prob in problems.values():
            peer.run_problem(prob, noise, variant)
        runs.append(time.perf_counter() - t0)
    total = episodes * len(cfg.conditions)
    best = min(runs)
    return {"variant": variant, "episodes_per_condition": episodes, "first_small_call_s": load_s, "warm_s": runs,
            "best_s": best,
            "episodes_per_s": total / best, "noise_draw_s": noise_s,
            "episodes_per_s_with_noise_draw": total / (best + noise_s)}


def peer_cold_process(episodes: int) -> dict:
    """The peer's first call in a new process with an empty Numba cache (``NUMBA_CACHE_DIR`` a new
    folder): compiling the kernels and running ``episodes`` per condition, timed inside the process
    (the noise is drawn before the clock starts), and then a second, warm call."""
    import tempfile

    code = (
        "import json, time, numpy as np\n"
        "from carx_jax import bench, bench_peer, peer\n"
        f"cfg = bench._cfg({episodes})\n"
        "probs = [peer.problem(cfg, n) for n in cfg.condition_names]\n"
        "noise = bench_peer._peer_noise(cfg)\n"
        "t0 = time.perf_counter()\n"
        "for p in probs: peer.run_problem(p, noise)\n"
        "first = time.perf_counter() - t0\n"
        "t0 = time.perf_counter()\n"
        "for p in probs: peer.run_problem(p, noise)\n"
        "print(json.dumps({'first_call_s': first, 'second_call_s': time.perf_counter() - t0}))\n"
    )
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code], check=True, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return {"episodes_per_condition": episodes, **row, "compile_s": max(row["first_call_s"] - row["second_call_s"], 0.0),
            "process_wall_s": wall}


def peer_bench(episodes: int, out: pathlib.Path, check_episodes: int = 8) -> dict:
    """``--peer``: check the Numba peer against the engine, then time both (see :mod:`carx_jax.peer`)."""
    try:
        import numba
    except ImportError:
        raise SystemExit('carx-jax-bench --peer needs numba: pip install -e ".[bench]"') from None

    bench = {"device": str(jax.devices()[0]), "xla_devices": len(jax.devices()), "cpu_count": os.cpu_count(),
             "jax": jax.__version__, "numba": numba.__version__, "numba_threads": numba.config.NUMBA_NUM_THREADS}
    print(f"carx-jax-bench --peer on {bench['device']} x {bench['xla_devices']} XLA devices, "
          f"numba {numba.__version__} with {bench['numba_threads']} threads ({os.cpu_count()} cores)", flush=True)
    bench["check"] = check_peer(check_episodes)
    print(f"  check: the peer picks the engine's controls on {check_episodes} episodes x {bench['check']['steps']} "
          "steps of each condition; largest |dy| " + ", ".join(
              f"{c} {bench['check'][c]['max_abs_diff_y']:.1e}" for c in ("coupled", "uncoupled")), flush=True)
    bench["engine"] = time_engine_warm(episodes)
    print(f"  engine, 2 x {episodes} episodes: best of 3 warm {bench['engine']['best_s']:.3f} s, "
          f"{bench['engine']['episodes_per_s']:,.0f} episodes/s", flush=True)
    bench["peer"] = time_peer(episodes)
    print(f"  peer,   2 x {episodes} episodes: best of 3 warm {bench['peer']['best_s']:.3f} s, "
          f"{bench['peer']['episodes_per_s']:,.0f} episodes/s ({bench['peer']['episodes_per_s_with_noise_draw']:,.0f} "
          f"with the noise draw, {bench['peer']['noise_draw_s']:.3f} s)", flush=True)
    bench["check_fast"] = check_peer(check_episodes, "fast")
    print(f"  check: the fast peer picks the engine's controls on {check_episodes} episodes x "
          f"{bench['check_fast']['steps']} steps of each condition; largest |dy| " + ", ".join(
              f"{c} {bench['check_fast'][c]['max_abs_diff_y']:.1e}" for c in ("coupled", "uncoupled")), flush=True)
    bench["peer_fast"] = time_peer(episodes, variant="fast")
    print(f"  fast peer, 2 x {episodes} episodes: best of 3 warm {bench['peer_fast']['best_s']:.3f} s, "
          f"{bench['peer_fast']['episodes_per_s']:,.0f} episodes/s "
          f"({bench['peer_fast']['episodes_per_s_with_noise_draw']:,.0f} with the noise draw)", flush=True)
    bench["peer_cold"] = peer_cold_process(episodes)
    print(f"  peer, new process, empty Numba cache: first call {bench['peer_cold']['first_call_s']:.2f} s "
          f"(compile ~{bench['peer_cold']['compile_s']:.2f} s), second {bench['peer_cold']['second_call_s']:.3f} s",
          flush=True)
    bench["engine_over_peer"] = bench["engine"]["episodes_per_s"] / bench["peer"]["episodes_per_s"]
    bench["engine_over_peer_fast"] = bench["engine"]["episodes_per_s"] / bench["peer_fast"]["episodes_per_s"]
    print(f"  engine/peer (warm episodes/s): {bench['engine_over_peer']:.2f}, engine/fast peer: "
          f"{bench['engine_over_peer_fast']:.2f}", flush=True)
    io.write_json(out / "peer.json", json.loads(json.dumps(bench)))
    print(f"wrote {out / 'peer.json'}")
    return bench


__all__ = ["check_peer", "peer_bench", "peer_cold_process", "time_engine_warm", "time_peer"]
