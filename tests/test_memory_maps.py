"""The memory-mapping guard (squealjax.memory_maps): compiled XLA programs
hold memory mappings until their caches are cleared, and at Linux's limit
(vm.max_map_count) XLA's compiler crashes the process, so squealjax clears
the caches before a new kernel where a process comes near it."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import squealjax as sj
from squealjax import memory_maps
from squealjax.kernels import batching


def test_count_and_limit_read_this_process():
    held = memory_maps.count()
    assert held is not None and held > 10  # the interpreter's and libraries' own
    assert memory_maps.limit() >= 1024


def test_compiled_programs_hold_mappings_until_the_caches_are_cleared():
    batching.clear_caches()
    jax.clear_caches()
    before = memory_maps.count()
    # three chunk lengths of the stability kernel: three compiled programs
    for n in (40, 80, 160):
        sj.is_stable("vonwagner", k=np.linspace(1e6, 1e7, n), mu=0.41)
    held = memory_maps.count()
    assert held > before + 30
    assert not memory_maps.relieve(fraction=1.0)  # far below the limit: nothing cleared
    assert batching.compiled.cache_info().currsize > 0
    with pytest.warns(RuntimeWarning, match="vm.max_map_count"):
        assert memory_maps.relieve(fraction=0.0)
    assert batching.compiled.cache_info().currsize == 0
    assert memory_maps.count() < held - 30  # the programs' mappings are gone


def test_a_new_kernel_near_the_limit_clears_first_and_still_answers(monkeypatch):
    expected = sj.Options(method="eigenvalues").is_stable("vonwagner", k=np.linspace(1e6, 1e7, 50), mu=0.37)
    batching.clear_caches()  # so the fast kernel below is a new one: compiled() makes it
    # a limit just below twice what the process holds: over CLEAR_FRACTION
    monkeypatch.setattr(memory_maps, "limit", lambda: int(memory_maps.count() / memory_maps.CLEAR_FRACTION) - 1)
    with pytest.warns(RuntimeWarning, match="caches were cleared"):
        got = sj.is_stable("vonwagner", k=np.linspace(1e6, 1e7, 50), mu=0.37)
    np.testing.assert_array_equal(got, expected)


def test_unreadable_proc_means_no_clearing(monkeypatch):
    monkeypatch.setattr(memory_maps, "count", lambda: None)
    assert not memory_maps.relieve(fraction=0.0)
