"""How Python calls compiled code past numba's dispatcher (common/jit.py): FastCall keeps one
overload per combination of the arguments' Python types, and a HeldGenerator draws the
generator's own stream."""

import copy
import pickle

import numpy as np

from telemu.common.jit import FastCall, HeldGenerator
from telemu.common.plant import saturate
from telemu.netem.link_path import corrupt_bit, corrupt_bit_held


def test_a_fast_call_never_runs_one_types_code_for_another():
    fast = FastCall(saturate)
    assert fast(7, 5) == 5  # compiled for ints first
    # A float after it must not be unboxed as an int (0.5 would become 0) by the int overload.
    assert fast(0.5, 5.0) == 0.5
    assert fast(-7.5, 5.0) == -5.0
    assert fast(3, 5) == 3
    assert len(fast._entries) == 2
    assert [fast(u, 2.0) for u in (-3.0, 1.25, 9.0)] == [saturate(u, 2.0) for u in (-3.0, 1.25, 9.0)]


def test_a_fast_call_is_shared_by_a_copy_and_rebuilt_by_pickle():
    fast = FastCall(saturate)
    fast(0.5, 1.0)
    assert copy.deepcopy(fast) is fast
    again = pickle.loads(pickle.dumps(fast))
    assert again.function is saturate and not again._entries
    assert again(4.0, 1.0) == 1.0


def test_a_held_generator_draws_the_generators_own_stream():
    held, twin = HeldGenerator(np.random.default_rng(11)), np.random.default_rng(11)
    through_held = [int(corrupt_bit_held(held, 100)) for _ in range(50)]
    assert through_held == [int(corrupt_bit(twin, 100)) for _ in range(50)]
    # Python's draws from the generator and the compiled ones through the holder are one stream.
    assert held.generator.random() == twin.random()
    assert int(corrupt_bit_held(held, 7)) == int(corrupt_bit(twin, 7))


def test_a_held_generator_copied_with_its_owner_draws_on_from_the_copy():
    owner = {"rng": np.random.default_rng(3)}
    owner["held"] = HeldGenerator(owner["rng"])
    corrupt_bit_held(owner["held"], 64)
    twin = copy.deepcopy(owner)
    assert twin["held"].generator is twin["rng"] is not owner["rng"]
    ahead = [int(corrupt_bit_held(owner["held"], 64)) for _ in range(20)]
    assert [int(corrupt_bit_held(twin["held"], 64)) for _ in range(20)] == ahead
    restored = pickle.loads(pickle.dumps(twin["held"]))
    assert int(corrupt_bit_held(restored, 64)) == int(corrupt_bit_held(twin["held"], 64))
