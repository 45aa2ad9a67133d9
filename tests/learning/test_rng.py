"""The generator of the compiled learners (lmdp.learning._rng) against its authors' reference.

``next_u64`` is xoshiro256** and ``new_state`` seeds it with splitmix64, both by Blackman and
Vigna ("Scrambled linear pseudorandom number generators", ACM TOMS 47(4), 2021; the reference C
sources ``xoshiro256starstar.c`` and ``splitmix64.c`` at https://prng.di.unimi.it/). The test
carries its own transcription of those C sources in pure Python (arbitrary-precision integers
masked to 64 bits, no numba, no numpy), checks the transcription against published outputs of
the reference code, then checks the library against the transcription.

Published outputs used:

- xoshiro256** from the state ``{1, 2, 3, 4}``: its first ten outputs, as printed by the
  reference C code (the test vector of the Rust ``rand_xoshiro`` crate and of many ports);
- splitmix64 from the seed 1234567 and from 0: its first outputs (the test vectors of
  ``splitmix64.c`` used by the same ports).
"""

from __future__ import annotations

import numpy as np
import pytest

from lmdp.learning._rng import new_state, next_u64, uniform

M64 = (1 << 64) - 1


# ---------------------------------------------------------------------------- the reference, transcribed
def rotl(x: int, k: int) -> int:
    """``static inline uint64_t rotl(const uint64_t x, int k)`` of xoshiro256starstar.c."""
    return ((x << k) | (x >> (64 - k))) & M64


def xoshiro256ss(s: list[int]) -> int:
    """``uint64_t next(void)`` of xoshiro256starstar.c, on the list ``s`` (advanced in place)."""
    result = (rotl((s[1] * 5) & M64, 7) * 9) & M64
    t = (s[1] << 17) & M64
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = rotl(s[3], 45)
    return result


def splitmix64(x: int) -> tuple[int, int]:
    """``uint64_t next(void)`` of splitmix64.c: (the output, the new state ``x``)."""
    x = (x + 0x9E3779B97F4A7C15) & M64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31), x


def splitmix64_stream(seed: int, k: int) -> list[int]:
    out, x = [], seed
    for _ in range(k):
        z, x = splitmix64(x)
        out.append(z)
    return out


#: xoshiro256** from the state {1, 2, 3, 4}: the first ten outputs of the reference C code.
XOSHIRO_1234 = [
    11520, 0, 1509978240, 1215971899390074240, 1216172134540287360, 607988272756665600,
    16172922978634559625, 8476171486693032832, 10595114339597558777, 2904607092377533576,
]
#: splitmix64 from the seed 1234567: its first five outputs.
SPLITMIX_1234567 = [6457827717110365317, 3203168211198807973, 9817491932198370423, 4593380528125082431,
                    16408922859458223821]
#: splitmix64 from the seed 0: its first four outputs.
SPLITMIX_0 = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F, 0xF88BB8A8724C81EC]


# ---------------------------------------------------------------------------- the transcription
def test_the_transcription_reproduces_the_published_xoshiro_outputs():
    s = [1, 2, 3, 4]
    assert [xoshiro256ss(s) for _ in XOSHIRO_1234] == XOSHIRO_1234


def test_the_transcription_reproduces_the_published_splitmix_outputs():
    assert splitmix64_stream(1234567, 5) == SPLITMIX_1234567
    assert splitmix64_stream(0, 4) == SPLITMIX_0


# ---------------------------------------------------------------------------- the library
def _state(words) -> np.ndarray:
    return np.array(words, dtype=np.uint64)


def test_next_u64_gives_the_published_outputs():
    s = _state([1, 2, 3, 4])
    assert [int(next_u64(s)) for _ in XOSHIRO_1234] == XOSHIRO_1234
    ref = [1, 2, 3, 4]
    for _ in XOSHIRO_1234:
        xoshiro256ss(ref)
    assert [int(w) for w in s] == ref  # and leaves the state where the reference leaves it


@pytest.mark.parametrize("words", [
    [1, 0, 0, 0],
    [M64, M64, M64, M64],  # every bit set: the multiplications and rotations wrap
    [0x8000000000000000, 1, 0x7FFFFFFFFFFFFFFF, 0xDEADBEEFCAFEBABE],
    SPLITMIX_0,
])
def test_next_u64_matches_the_reference_on_other_states(words):
    s, ref = _state(words), list(words)
    got = [int(next_u64(s)) for _ in range(2000)]
    assert got == [xoshiro256ss(ref) for _ in range(2000)]
    assert [int(w) for w in s] == ref


def test_uniform_is_the_top_53_bits():
    s, ref = _state([1, 2, 3, 4]), [1, 2, 3, 4]
    for _ in range(1000):
        u = uniform(s)
        assert u == (xoshiro256ss(ref) >> 11) / 2.0**53
        assert 0.0 <= u < 1.0
    assert uniform(_state([0, 0, 0, 0])) == 0.0  # the all-zero state is a fixed point: new_state avoids it


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**63 - 1, 2**64 + 5])
def test_new_state_is_splitmix64_from_the_numpy_draw(seed):
    """``new_state(seed)`` draws one 63-bit integer from ``numpy.random.default_rng(seed)`` and
    expands it into the four state words by splitmix64, as the authors recommend."""
    x = int(np.random.default_rng(seed).integers(0, 2**63, dtype=np.int64))
    assert [int(w) for w in new_state(seed)] == splitmix64_stream(x, 4)


def test_new_state_takes_a_generator_and_is_reproducible():
    a = new_state(np.random.default_rng(7))
    b = new_state(7)
    assert a.dtype == np.uint64 and a.shape == (4,) and a.any()
    assert np.array_equal(a, b)
    assert not np.array_equal(new_state(7), new_state(8))
