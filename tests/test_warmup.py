"""The install step that fills numba's cache (python -m lmdp._warmup)."""

from __future__ import annotations


def test_warmup_runs_every_compiled_path_of_a_first_command():
    from lmdp._warmup import warm

    assert warm() > 0.0
