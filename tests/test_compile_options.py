"""A controller's XLA compile options (``Controller.compile_options``): they reach its run's compilation on
a CPU and nowhere else, an option the installed XLA does not know is dropped with one warning, and the
planning agents declare theirs while the one-step agents declare none."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carx_jax import controllers, load_config, montecarlo
from carx_jax.agent import plan
from carx_jax.engine import groups as engine_groups
from carx_jax.engine import program

FOUR = ["episodes=4", "steps=6", "mc.chunk_size=4", "output.figures=false", "mc.progress=off"]


class FakeLowered:
    """Records what it was compiled with; refuses the options named in ``unknown`` as XLA does."""

    def __init__(self, unknown=(), other_error=None):
        self.calls, self.unknown, self.other_error = [], set(unknown), other_error

    def compile(self, options=None):
        self.calls.append(None if options is None else dict(options))
        if self.other_error is not None:
            raise self.other_error
        for name in options or {}:
            if name in self.unknown:
                raise RuntimeError(f"INVALID_ARGUMENT: No such compile option: '{name}'")
        return "compiled"


@pytest.fixture(autouse=True)
def forget_refused(monkeypatch):
    monkeypatch.setattr(program, "_UNKNOWN_OPTIONS", set())


def test_the_options_reach_a_cpu_compilation_and_no_other():
    low = FakeLowered()
    assert program.compile_run(low, (("xla_a", False), ("xla_b", 3)), "cpu") == "compiled"
    assert low.calls == [{"xla_a": False, "xla_b": 3}]
    for platform, options in (("gpu", (("xla_a", False),)), ("cpu", ())):
        low = FakeLowered()
        program.compile_run(low, options, platform)
        assert low.calls == [None]


def test_an_option_this_xla_does_not_know_is_dropped_with_one_warning(caplog):
    low = FakeLowered(unknown={"xla_gone"})
    with caplog.at_level(logging.WARNING, logger="carx_jax.montecarlo"):
        assert program.compile_run(low, (("xla_gone", False), ("xla_kept", 1)), "cpu") == "compiled"
    assert low.calls == [{"xla_gone": False, "xla_kept": 1}, {"xla_kept": 1}]
    assert [r.getMessage() for r in caplog.records if "no compile option 'xla_gone'" in r.getMessage()]
    caplog.clear()
    again = FakeLowered(unknown={"xla_gone"})
    with caplog.at_level(logging.WARNING, logger="carx_jax.montecarlo"):
        program.compile_run(again, (("xla_gone", False),), "cpu")
    assert again.calls == [None] and not caplog.records  # remembered: not tried, not warned again


def test_other_compilation_errors_are_raised():
    with pytest.raises(ValueError, match="out of memory"):
        program.compile_run(FakeLowered(other_error=ValueError("out of memory")), (("xla_a", False),), "cpu")


def test_a_real_compilation_takes_the_planners_options_and_refuses_unknown_ones_as_assumed():
    """Against the installed XLA: the planner's options compile, and an unknown option's error carries
    the text compile_run looks for (so a renamed option degrades to a warning, not a crash)."""
    low = jax.jit(lambda x: jnp.sin(x) * 2.0 + x).lower(jnp.arange(4.0))
    want = np.sin(np.arange(4.0)) * 2.0 + np.arange(4.0)
    np.testing.assert_allclose(program.compile_run(low, plan.CPU_COMPILE_OPTIONS, "cpu")(jnp.arange(4.0)), want,
                               rtol=1e-15)
    fallback = program.compile_run(low, (("xla_cpu_no_such_option_here", True),), "cpu")
    np.testing.assert_allclose(fallback(jnp.arange(4.0)), want, rtol=1e-15)
    assert "xla_cpu_no_such_option_here" in program._UNKNOWN_OPTIONS


def test_planning_agents_declare_the_options_and_the_one_step_agents_none():
    for overrides, want in (([], ()), (["agent.optimizer=exact"], ()),
                            (["agent.optimizer=newton", "agent.horizon=2"], plan.CPU_COMPILE_OPTIONS),
                            (["agent.optimizer=optax", "agent.horizon=2"], plan.CPU_COMPILE_OPTIONS)):
        cfg = load_config([*FOUR, *overrides])
        built = engine_groups.build_controllers(cfg)
        assert {c.compile_options for c in built.values()} == {want}, overrides
    zero = controllers.build("zero", controllers.entry("zero").settings(), load_config(FOUR).context("coupled"))
    assert zero.compile_options == ()


def test_the_engine_compiles_each_group_with_its_controllers_options(monkeypatch):
    seen = []
    real = program.compile_run

    def recording(lowered, options, platform):
        seen.append((options, platform))
        return real(lowered, options, platform)

    monkeypatch.setattr(program, "compile_run", recording)
    program.clear_compiled()
    cfg = load_config([*FOUR, "agent.optimizer=newton", "agent.horizon=2", "conditions=[coupled,zero]"])
    res = montecarlo.run(cfg)
    assert sorted(seen) == sorted([(plan.CPU_COMPILE_OPTIONS, "cpu"), ((), "cpu")])
    assert np.all(np.isfinite(res["coupled"].summaries["final_error"]))
