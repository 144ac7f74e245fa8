"""The benchmark's command-line entries that decide what is timed (nothing is timed here)."""

import pytest

from carx_jax import bench


def test_a_condition_entry_may_name_its_chunk_size():
    assert bench._condition_entry("lqg") == ("lqg", None)
    assert bench._condition_entry("lqg@5000") == ("lqg", 5000)


@pytest.mark.parametrize("entry", ["lqg@", "lqg@x", "lqg@0", "lqg@-5", "lqg@2.5"])
def test_a_bad_chunk_in_a_condition_entry_is_named(entry):
    with pytest.raises(SystemExit) as err:
        bench._condition_entry(entry)
    assert repr(entry) in str(err.value) and "integer >= 1" in str(err.value)
