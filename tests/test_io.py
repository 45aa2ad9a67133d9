"""lmdp.io: round trips of every kind, atomic writes, and clear errors for bad files."""

from __future__ import annotations

import errno
import json
import os
import pickle
import stat
import tempfile
import warnings
import zipfile
from dataclasses import replace
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import lmdp.io as lio
from conftest import lmdp_cases
from lmdp.basis import Basis, Exact, Truncated, presolve
from lmdp.domains import GridWorld, Taxi
from lmdp.io import FORMAT_VERSION, FormatError, load, save
from lmdp.mdp import MDP
from lmdp.model import LMDP
from lmdp.multitask import MultitaskLMDP
from lmdp.solve import Solution, solve


# ---------------------------------------------------------------------------- fixtures and helpers
@pytest.fixture(scope="module")
def grid():
    return GridWorld.named("paper")


@pytest.fixture(scope="module")
def model(grid):
    return grid.to_lmdp()


def small_model(transition_rewards: bool = False) -> LMDP:
    P = np.array([[0.2, 0.5, 0.3, 0.0], [0.4, 0.0, 0.3, 0.3], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    r = np.array([-0.5, -np.inf, 1.0, -np.inf])
    R = None
    if transition_rewards:
        R = sp.csr_matrix(np.where(P > 0, np.arange(16).reshape(4, 4) * -0.1, 0.0))
    return LMDP(sp.csr_matrix(P), r, [False, False, True, True], temperature=0.7, transition_rewards=R)


def assert_same_csr(a, b):
    assert a.shape == b.shape
    for part in ("data", "indices", "indptr"):
        np.testing.assert_array_equal(getattr(a, part), getattr(b, part))


def assert_same_lmdp(a: LMDP, b: LMDP):
    assert type(b) is LMDP
    assert_same_csr(a.P, b.P)
    np.testing.assert_array_equal(a.rewards, b.rewards)
    np.testing.assert_array_equal(a.terminal, b.terminal)
    assert a.temperature == b.temperature
    assert (a.transition_rewards is None) == (b.transition_rewards is None)
    if a.transition_rewards is not None:
        assert_same_csr(a.transition_rewards, b.transition_rewards)
    assert repr(a) == repr(b)


def assert_same_solution(a: Solution, b: Solution):
    assert type(b) is Solution
    assert_same_lmdp(a.model, b.model)
    for f in ("z", "V", "trace"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    for f in ("converged", "n_iter", "method", "seconds", "discount", "underflow"):
        assert getattr(a, f) == getattr(b, f), f
    assert a.residual == b.residual or (np.isnan(a.residual) and np.isnan(b.residual))
    assert not b.z.flags.writeable and not b.V.flags.writeable
    assert repr(a) == repr(b)


def rewrite(src: Path, dst: Path, *, meta=None, arrays=None, fix_checksum: bool = True) -> Path:
    """Copy an lmdp file, editing its metadata and arrays; optionally recompute the checksum."""
    with np.load(src, allow_pickle=False) as f:
        old = json.loads(f["__meta__"].item())
        data = {k: f[k] for k in f.files if k != "__meta__"}
    new = meta(old) if meta else old
    data = arrays(data) if arrays else data
    if fix_checksum:
        new["arrays"] = {k: {"dtype": a.dtype.str, "shape": list(a.shape), "order": lio._order(a)}
                         for k, a in sorted(data.items())}
        new["sha256"] = lio._checksum(new, data)
    np.savez(dst, __meta__=np.array(json.dumps(new)), **data)
    return dst


def loaded_or_error(path: Path, original) -> str:
    """Load ``path``: "same" when it gives ``original`` back, "error" for a FormatError."""
    try:
        back = load(path)
    except FormatError:
        return "error"
    assert_same_lmdp(original, back)
    return "same"


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("transition_rewards", [False, True])
@pytest.mark.parametrize("compressed", [False, True])
def test_lmdp_round_trip(tmp_path, transition_rewards, compressed):
    m = small_model(transition_rewards)
    path = save(tmp_path / "m.npz", m, compressed=compressed)
    assert path == tmp_path / "m.npz"
    back = load(path)
    assert_same_lmdp(m, back)
    np.testing.assert_array_equal(solve(back).V, solve(m).V)


def test_grid_lmdp_round_trip_str_and_pathlib(tmp_path, model):
    p1 = save(str(tmp_path / "a.npz"), model)
    p2 = save(tmp_path / "b.npz", model)
    assert isinstance(p1, Path) and isinstance(p2, Path)
    assert_same_lmdp(model, load(str(p1)))
    assert_same_lmdp(model, load(p2, kind="LMDP"))


def test_suffix_appended_like_numpy(tmp_path, model):
    assert save(tmp_path / "model", model) == tmp_path / "model.npz"
    assert save(str(tmp_path / "model.bin"), model) == tmp_path / "model.bin.npz"
    assert save(tmp_path / "deep" / "er" / "m", model) == tmp_path / "deep" / "er" / "m.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep", "model.bin.npz", "model.npz"]


def test_save_replaces_an_existing_file(tmp_path, model):
    path = save(tmp_path / "x.npz", model)
    save(path, small_model())
    assert_same_lmdp(small_model(), load(path))
    assert [p.name for p in tmp_path.iterdir()] == ["x.npz"]


@pytest.mark.parametrize("make", [
    lambda: GridWorld.named("paper").to_mdp(slip=0.1),
    lambda: GridWorld.named("paper").to_mdp(discount=0.9),
    lambda: Taxi().to_mdp(discount=0.95),
    lambda: MDP([np.array([[0.5, 0.5], [0.0, 1.0]]), np.eye(2)],
                [sp.csr_matrix([[-1.0, -2.0], [0.0, 0.0]]), sp.csr_matrix([[-0.5, 0.0], [0.0, 0.0]])],
                [False, True]),
], ids=["grid-slip", "grid-discount", "taxi", "per-transition"])
def test_mdp_round_trip(tmp_path, make):
    m = make()
    back = load(save(tmp_path / "mdp", m), kind=MDP)
    assert type(back) is MDP
    assert_same_csr(m.P_stack, back.P_stack)
    np.testing.assert_array_equal(m.R_stack, back.R_stack)
    np.testing.assert_array_equal(m.R, back.R)
    np.testing.assert_array_equal(m.terminal, back.terminal)
    np.testing.assert_array_equal(m.dead, back.dead)
    assert (m.n_states, m.n_actions, m.discount) == (back.n_states, back.n_actions, back.discount)
    assert repr(m) == repr(back)


@pytest.mark.parametrize("kwargs", [
    {}, {"method": "power"}, {"method": "direct"}, {"method": "newton"}, {"method": "newton", "discount": 0.9},
    {"method": "power", "max_iter": 3},
])
def test_solution_round_trip(tmp_path, model, kwargs):
    sol = solve(model, **kwargs)
    back = load(save(tmp_path / "sol", sol), kind="Solution")
    assert_same_solution(sol, back)
    assert_same_csr(sol.policy, back.policy)


def test_solution_with_nan_residual_and_transition_rewards(tmp_path):
    m = small_model(transition_rewards=True)
    mt = MultitaskLMDP(presolve(m))
    sol = mt.solve_task([0.5, -1.0], check=False)
    assert np.isnan(sol.residual)
    assert_same_solution(sol, load(save(tmp_path / "s", sol)))


def test_multitask_round_trip_solves_the_same_tasks(tmp_path, grid):
    m = grid.to_lmdp()
    mt = MultitaskLMDP(presolve(m))
    back = load(save(tmp_path / "mt", mt), kind="MultitaskLMDP")
    assert type(back) is MultitaskLMDP
    assert_same_lmdp(mt.model, back.model)
    np.testing.assert_array_equal(mt.log_Z_N, back.log_Z_N)
    np.testing.assert_array_equal(mt.Q_T, back.Q_T)
    assert back.info == mt.info
    rng = np.random.default_rng(0)
    for r_T in [m.rewards[m.T], rng.uniform(-3, 3, m.T.size), np.full(m.T.size, -50.0)]:
        a, b = mt.solve_task(r_T), back.solve_task(r_T)
        np.testing.assert_array_equal(a.V, b.V)
        assert (a.converged, a.residual) == (b.converged, b.residual)


def test_multitask_custom_basis_round_trip(tmp_path):
    m = small_model()
    mt = MultitaskLMDP(presolve(m, Exact("stable"), Q_T=np.array([[1.0, 0.5, 0.0], [0.0, 0.5, 2.0]])))
    back = load(save(tmp_path / "mt", mt, compressed=False))
    np.testing.assert_array_equal(mt.Q_T, back.Q_T)
    np.testing.assert_array_equal(mt.log_Z_N, back.log_Z_N)
    np.testing.assert_array_equal(mt.solve_task([0.3, -0.2]).V, back.solve_task([0.3, -0.2]).V)


def test_multitask_not_presolved_round_trip(tmp_path, model):
    mt = MultitaskLMDP(model)
    back = load(save(tmp_path / "mt", mt))
    with pytest.raises(ValueError, match="presolve"):
        back.log_Z_N  # noqa: B018
    assert back.info is None and back.basis is None
    with pytest.warns(DeprecationWarning):  # the in-place presolve of the older API still works on it
        np.testing.assert_array_equal(back.presolve().log_Z_N, presolve(model).log_Z_N)


def test_truncated_basis_stays_truncated(tmp_path):
    grid = GridWorld.open(12, 12, goal=(0, 0))
    m = grid.to_lmdp()
    mt = MultitaskLMDP(presolve(m, Truncated(radius=3)))
    back = load(save(tmp_path / "mt", mt))
    assert back.info == mt.info and "radius" in back.info.method
    assert back.is_truncated and back.basis.strategy == Truncated(radius=3)
    with np.load(tmp_path / "mt.npz") as f:
        stored = json.loads(f["__meta__"].item())["attrs"]["basis"]
    assert stored["strategy"] == {"kind": "Truncated", "margin": None, "radius": 3}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, b = mt.solve_task(m.rewards[m.T]), back.solve_task(m.rewards[m.T])
    np.testing.assert_array_equal(a.V, b.V)
    assert a.method == b.method


def test_a_margin_basis_is_saved_by_its_entries(tmp_path):
    grid = GridWorld.open(30, 30, goal=(0, 0))
    m = grid.to_lmdp()
    mt = MultitaskLMDP(presolve(m, Truncated(margin=10)))
    back = load(save(tmp_path / "mt", mt))
    assert back.log_Z_N_entries is not None and back.is_truncated
    np.testing.assert_array_equal(back.log_Z_N, mt.log_Z_N)
    with np.load(tmp_path / "mt.npz") as f:
        assert "log_Z_N" not in f.files and "log_Z_N.data" in f.files
        assert json.loads(f["__meta__"].item())["attrs"]["basis"]["storage"] == "entries"


@pytest.mark.parametrize("strategy", [Exact(), Exact("stable"), Truncated(margin=20), Truncated(radius=4)], ids=repr)
def test_basis_round_trip_keeps_every_public_field(tmp_path, model, strategy):
    b = presolve(model, strategy)
    back = load(save(tmp_path / "b", b), kind=Basis)
    assert type(back) is Basis and type(back.log_Z_N) is type(b.log_Z_N)
    for name in ("strategy", "method", "tol", "converged", "unconverged", "sweeps", "entries", "seconds",
                 "dask_workers", "description", "memory_bytes", "truncated", "identity"):
        assert getattr(back, name) == getattr(b, name), name
    np.testing.assert_array_equal(back.toarray(), b.toarray())
    assert_same_lmdp(b.model, back.model)
    with pytest.raises(FormatError, match="holds a Basis, not a MultitaskLMDP"):
        load(tmp_path / "b.npz", kind="MultitaskLMDP")


DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize("name, strategy, method", [
    ("v1_exact", Exact(), "direct"), ("v1_margin", Truncated(margin=20), "stable"),
    ("v1_radius", Truncated(radius=3), "stable"), ("v1_tasks", Exact("stable"), "stable"),
])
def test_files_of_format_1_still_load(tmp_path, name, strategy, method):
    """Fixtures written by lmdp 0.1.0 (format version 1): the same basis as a presolve today."""
    with np.load(DATA / f"{name}.npz") as f:
        assert json.loads(f["__meta__"].item())["format_version"] == 1
    mt = load(DATA / f"{name}.npz", kind=MultitaskLMDP)
    b = mt.basis
    assert b.strategy == strategy and b.method == method and b.converged
    assert b.tol is None and b.sweeps is None and b.unconverged == 0  # not recorded in format 1
    fresh = presolve(mt.model, strategy, Q_T=b.Q_T)
    np.testing.assert_allclose(b.toarray(), fresh.toarray(), rtol=1e-9)
    assert b.entries == fresh.entries and mt.info.method == MultitaskLMDP(fresh).info.method
    again = load(save(tmp_path / "again", mt))  # written back in today's format
    np.testing.assert_array_equal(again.log_Z_N, mt.log_Z_N)
    assert again.basis.strategy == b.strategy


def test_an_unsolved_file_of_format_1_loads_without_a_basis():
    mt = load(DATA / "v1_unsolved.npz")
    assert mt.basis is None and mt.identity and mt.n_tasks == 2


def test_a_format_1_basis_with_a_bad_method_is_a_format_error(tmp_path):
    def edit(meta):
        meta["attrs"]["info"]["method"] = "stable (width 3)"
        return meta

    with pytest.raises(FormatError, match="a truncated basis of method 'stable \\(width 3\\)'"):
        load(rewrite(DATA / "v1_radius.npz", tmp_path / "bad.npz", meta=edit))


def test_a_stored_basis_that_does_not_validate_is_a_format_error(tmp_path, model):
    path = save(tmp_path / "b", presolve(model))

    def edit(meta):
        meta["attrs"]["basis"]["strategy"] = {"kind": "Truncated", "margin": None, "radius": None}
        return meta

    with pytest.raises(FormatError, match="the stored basis strategy does not validate: Truncated needs"):
        load(rewrite(path, tmp_path / "bad.npz", meta=edit))

    def edit_kind(meta):
        meta["attrs"]["basis"]["strategy"] = {"kind": "Guess"}
        return meta

    with pytest.raises(FormatError, match="unknown basis strategy 'Guess'"):
        load(rewrite(path, tmp_path / "bad2.npz", meta=edit_kind))


def test_an_incomplete_basis_cannot_be_made_so_cannot_be_saved(model):
    b = presolve(model)
    full = b.log_Z_N
    with pytest.raises(ValueError, match="not a basis of this model: shape"):
        replace(b, log_Z_N=full[:, :0])  # as if presolve had stopped before the first column
    with pytest.raises(ValueError, match="not a basis of this model: NaN"):
        replace(b, log_Z_N=np.where(np.arange(full.shape[1]) == 0, np.nan, full))
    with pytest.raises(ValueError, match="not a basis of this model: shape"):
        replace(b, model=GridWorld.named("tiny").to_lmdp())


@settings(max_examples=25, deadline=None)
@given(case=st.one_of(lmdp_cases(), lmdp_cases(transition_rewards=True)), compressed=st.booleans())
def test_random_lmdp_round_trip(case, compressed):
    m = case.model
    with tempfile.TemporaryDirectory() as folder:
        back = load(save(Path(folder) / "m", m, compressed=compressed))
        assert_same_lmdp(m, back)
        sol = solve(m, method="newton")
        assert_same_solution(sol, load(save(Path(folder) / "s", sol, compressed=compressed)))


# ---------------------------------------------------------------------------- atomic writes
@pytest.mark.parametrize("exc", [OSError("No space left on device"), KeyboardInterrupt()])
def test_interrupted_save_leaves_the_old_file(tmp_path, model, monkeypatch, exc):
    path = save(tmp_path / "m.npz", small_model())
    before = path.read_bytes()
    real = lio._write_npz

    def half_then_fail(f, members, compressed):
        buf = BytesIO()
        real(buf, members, compressed)
        f.write(buf.getvalue()[: buf.tell() // 2])
        raise exc

    monkeypatch.setattr(lio, "_write_npz", half_then_fail)
    with pytest.raises(type(exc)):
        save(path, model)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]
    assert_same_lmdp(small_model(), load(path))


def test_failed_rename_leaves_the_old_file(tmp_path, model, monkeypatch):
    path = save(tmp_path / "m.npz", small_model())
    before = path.read_bytes()

    def refuse(src, dst):
        raise PermissionError("rename refused")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(PermissionError):
        save(path, model)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
def test_file_mode_follows_umask_and_existing_file(tmp_path, model):
    old = os.umask(0o027)
    try:
        path = save(tmp_path / "new", model)
        assert stat.S_IMODE(path.stat().st_mode) == 0o640
        os.chmod(path, 0o604)
        save(path, model)
        assert stat.S_IMODE(path.stat().st_mode) == 0o604
    finally:
        os.umask(old)


# ---------------------------------------------------------------------------- bad files
@pytest.fixture
def good(tmp_path, model):
    return save(tmp_path / "good.npz", model)


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.999])
def test_truncated_file(tmp_path, good, keep):
    raw = good.read_bytes()
    bad = tmp_path / "cut.npz"
    bad.write_bytes(raw[: int(len(raw) * keep)])
    with pytest.raises(FormatError, match=r"cut\.npz: truncated or corrupted") as info:
        load(bad)
    assert info.value.__cause__ is not None  # the zipfile error, chained


def test_every_truncation_is_an_error(tmp_path):
    raw = save(tmp_path / "s.npz", small_model(), compressed=False).read_bytes()
    bad = tmp_path / "cut.npz"
    for n in range(0, len(raw), 13):
        bad.write_bytes(raw[:n])
        with pytest.raises(FormatError, match="cut.npz: "):
            load(bad)


def test_flipped_byte_in_an_array(tmp_path, model):
    path = save(tmp_path / "m.npz", model, compressed=False)
    raw = bytearray(path.read_bytes())
    at = raw.find(model.P.data.tobytes())
    assert at > 0
    raw[at + model.P.data.nbytes // 2] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match=r"m\.npz: truncated or corrupted"):
        load(path)


def test_flipped_byte_in_a_compressed_array(tmp_path, model):
    path = save(tmp_path / "m.npz", model, compressed=True)
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("rewards.npy")
    raw = bytearray(path.read_bytes())
    name_len, extra_len = np.frombuffer(bytes(raw[info.header_offset + 26: info.header_offset + 30]), "<u2")
    start = info.header_offset + 30 + int(name_len) + int(extra_len)
    raw[start + info.compress_size // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="truncated or corrupted"):
        load(path)


def test_changed_array_with_valid_zip_fails_the_checksum(tmp_path, good):
    def edit(arrays):
        arrays["rewards"] = arrays["rewards"].copy()
        arrays["rewards"][3] -= 1e-9
        return arrays

    bad = rewrite(good, tmp_path / "bad.npz", arrays=edit, fix_checksum=False)
    with pytest.raises(FormatError, match=r"bad\.npz: truncated or corrupted \(checksum mismatch\)"):
        load(bad)


def test_changed_metadata_fails_the_checksum(tmp_path, good):
    def edit(meta):
        meta["attrs"]["temperature"] = 2.0
        return meta

    with pytest.raises(FormatError, match="checksum mismatch"):
        load(rewrite(good, tmp_path / "bad.npz", meta=edit, fix_checksum=False))


@pytest.mark.slow
def test_flipping_any_byte_never_gives_a_raw_error_or_wrong_data(tmp_path):
    m = small_model(transition_rewards=True)
    for compressed in (False, True):
        raw = save(tmp_path / "s.npz", m, compressed=compressed).read_bytes()
        bad = tmp_path / "flip.npz"
        seen = set()
        for i in range(0, len(raw), 7):
            b = bytearray(raw)
            b[i] ^= 0x5A
            bad.write_bytes(bytes(b))
            seen.add(loaded_or_error(bad, m))
        assert "error" in seen


def test_foreign_npz(tmp_path):
    path = tmp_path / "plain.npz"
    np.savez(path, a=np.arange(3), b=np.ones(2))
    with pytest.raises(FormatError, match=r"plain\.npz: not an lmdp file \(no __meta__ entry; arrays: a, b\)"):
        load(path)
    sp.save_npz(tmp_path / "sparse.npz", sp.eye(3, format="csr"))
    with pytest.raises(FormatError, match="no __meta__ entry"):
        load(tmp_path / "sparse.npz")


def test_other_format_in_meta(tmp_path, good):
    bad = rewrite(good, tmp_path / "bad.npz", meta=lambda m: {**m, "format": "other"})
    with pytest.raises(FormatError, match=r"not an lmdp file \(format 'other'"):
        load(bad)


@pytest.mark.parametrize("content, message", [
    (b"", "the file is empty"),
    (b"hello, world\n", r"not a \.npz zip archive"),
    (pickle.dumps({"P": 1}), r"not a \.npz zip archive"),
])
def test_not_a_zip_file(tmp_path, content, message):
    path = tmp_path / "x.npz"
    path.write_bytes(content)
    with pytest.raises(FormatError, match=rf"x\.npz: not an lmdp file \({message}"):
        load(path)


def test_npy_file(tmp_path):
    np.save(tmp_path / "a.npy", np.arange(4))
    with pytest.raises(FormatError, match=r"a NumPy \.npy array file"):
        load(tmp_path / "a.npy")


def test_pickled_members_are_never_unpickled(tmp_path, good):
    path = tmp_path / "evil.npz"
    np.savez(path, __meta__=np.array([{"format": "lmdp"}], dtype=object))
    with pytest.raises(FormatError, match="evil.npz"):
        load(path)

    with np.load(good) as f:
        meta = f["__meta__"]
        data = {k: f[k] for k in f.files if k != "__meta__"}
    data["rewards"] = np.array([print], dtype=object)
    np.savez(path, __meta__=meta, **data)
    with pytest.raises(FormatError, match="evil.npz: .*rewards"):
        load(path)


def test_future_format_version(tmp_path, good):
    bad = rewrite(good, tmp_path / "new.npz", meta=lambda m: {**m, "format_version": FORMAT_VERSION + 1,
                                                             "lmdp_version": "9.0"})
    with pytest.raises(FormatError, match=rf"new\.npz: written in format version {FORMAT_VERSION + 1} \(by lmdp 9\.0\)"
                                          rf".* reads format version {FORMAT_VERSION} and older: upgrade lmdp"):
        load(bad)


@pytest.mark.parametrize("version", [0, -1, "1", True, None, 1.0])
def test_bad_format_version(tmp_path, good, version):
    bad = rewrite(good, tmp_path / "bad.npz", meta=lambda m: {**m, "format_version": version})
    with pytest.raises(FormatError, match="corrupted metadata"):
        load(bad)


def test_unknown_kind_in_file(tmp_path, good):
    bad = rewrite(good, tmp_path / "bad.npz", meta=lambda m: {**m, "kind": "Hierarchy"})
    with pytest.raises(FormatError, match="unknown kind 'Hierarchy'"):
        load(bad)


def test_wrong_kind_requested(tmp_path, model):
    path = save(tmp_path / "sol", solve(model))
    with pytest.raises(FormatError, match=r"sol\.npz: holds a Solution, not an LMDP"):
        load(path, kind="LMDP")
    with pytest.raises(FormatError, match="holds a Solution, not a MultitaskLMDP"):
        load(path, kind=MultitaskLMDP)
    assert isinstance(load(path, kind=Solution), Solution)
    with pytest.raises(ValueError, match="unknown kind 'solution'") as info:
        load(path, kind="solution")
    assert not isinstance(info.value, FormatError)


def test_invalid_json_metadata(tmp_path, good):
    with np.load(good) as f:
        data = {k: f[k] for k in f.files if k != "__meta__"}
    path = tmp_path / "bad.npz"
    np.savez(path, __meta__=np.array('{"format": "lmdp", '), **data)
    with pytest.raises(FormatError, match="invalid JSON"):
        load(path)
    np.savez(path, __meta__=np.frombuffer(b"{}", np.uint8), **data)
    with pytest.raises(FormatError, match="not a JSON string"):
        load(path)


def test_stored_model_is_validated_again(tmp_path, good):
    def edit(arrays):
        arrays["P.data"] = arrays["P.data"] * 0.5  # rows no longer sum to one
        return arrays

    with pytest.raises(FormatError, match="the stored LMDP does not validate: P is not row-stochastic") as info:
        load(rewrite(good, tmp_path / "bad.npz", arrays=edit))
    assert isinstance(info.value.__cause__, ValueError)


@pytest.mark.parametrize("edit, message", [
    (lambda a: {**a, "rewards": a["rewards"][:-1]}, r"array 'rewards' has shape \(\d+,\), expected \(\d+,\)"),
    (lambda a: {**a, "terminal": a["terminal"].astype(np.int8)}, "array 'terminal' has dtype |i1"),
    (lambda a: {**a, "P.indices": a["P.indices"] + 10_000}, r"sparse matrix P: indices must be < \d+"),
    (lambda a: {**a, "extra": np.zeros(2)}, "arrays this kind does not have: extra"),
    (lambda a: {k: v for k, v in a.items() if k != "terminal"}, "array 'terminal' missing"),
])
def test_structural_errors_with_valid_checksum(tmp_path, good, edit, message):
    with pytest.raises(FormatError, match=message):
        load(rewrite(good, tmp_path / "bad.npz", arrays=edit))


def test_metadata_array_list_must_match_the_archive(tmp_path, good):
    def drop(meta):
        meta["arrays"].pop("rewards")
        return meta

    with pytest.raises(FormatError, match="arrays not in the metadata: rewards"):
        load(rewrite(good, tmp_path / "bad.npz", meta=drop, fix_checksum=False))


def test_type_errors(tmp_path, model):
    with pytest.raises(TypeError, match="saves LMDP, MDP, Solution, Basis, MultitaskLMDP; got dict"):
        save(tmp_path / "x", {})
    with pytest.raises(TypeError, match="the file comes first"):
        save(model, tmp_path / "x")
    with pytest.raises(TypeError, match="file objects are not supported"):
        save(BytesIO(), model)
    with pytest.raises(TypeError, match="file objects are not supported"):
        load(BytesIO())
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing.npz")
    assert list(tmp_path.iterdir()) == []


def test_metadata_is_readable_json(tmp_path, model):
    path = save(tmp_path / "sol", solve(model, method="power"))
    with zipfile.ZipFile(path) as zf:
        assert zf.namelist()[0] == "__meta__.npy"
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(f["__meta__"].item())
    assert meta["format"] == "lmdp" and meta["format_version"] == FORMAT_VERSION and meta["kind"] == "Solution"
    assert meta["attrs"]["discount"] is None and meta["attrs"]["method"] == "power"
    assert meta["arrays"]["V"] == {"dtype": "<f8", "shape": [model.n_states], "order": "C"}
    assert len(meta["sha256"]) == 64


def test_a_zip_member_flagged_encrypted_is_a_format_error(tmp_path):
    p = save(tmp_path / "m", GridWorld.named("tiny").to_lmdp())
    b = bytearray(p.read_bytes())
    i = b.find(b"PK\x01\x02")  # the first central-directory entry: set its "encrypted" bit
    b[i + 8] |= 1
    p.write_bytes(bytes(b))
    with pytest.raises(FormatError, match=str(p.name)):
        load(p)


def test_a_margin_basis_loaded_back_blends_like_the_original(tmp_path):
    m = GridWorld.named("paper").to_lmdp()
    mt = MultitaskLMDP(presolve(m, Truncated(margin=20)))
    back = load(save(tmp_path / "mt", mt))
    assert back.log_Z_N_entries is not None and mt.n_tasks > 1
    r_T = np.random.default_rng(0).uniform(-3, 3, m.T.size)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(back.solve_task(r_T, check=False).V, mt.solve_task(r_T, check=False).V)


def test_saving_through_a_symlink_replaces_its_target(tmp_path):
    target = tmp_path / "real.npz"
    link = tmp_path / "link.npz"
    save(target, GridWorld.named("tiny").to_lmdp())
    link.symlink_to(target)
    save(link, GridWorld.named("paper").to_lmdp())
    assert link.is_symlink() and load(link).n_states == load(target).n_states == 165


# ---------------------------------------------------------------------------- declared sizes checked first
def write_zip(path: Path, meta: dict, arrays: dict, *, huge=None, sizes=None) -> Path:
    """An archive as np.savez_compressed writes it; ``huge=(name, n)`` writes ``name`` as ``n`` zeros
    (float64, streamed: never held in memory); ``sizes={member: size}`` sets the uncompressed size the
    central directory declares."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        with zf.open("__meta__.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array(fh, np.array(json.dumps(meta)))
        for name, a in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fh:
                if huge and name == huge[0]:
                    np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False,
                                                              "shape": (huge[1],)})
                    zeros, left = bytes(1 << 20), huge[1] * 8
                    while left:
                        fh.write(zeros[: min(left, len(zeros))])
                        left -= min(left, len(zeros))
                else:
                    np.lib.format.write_array(fh, a)
        for member, size in (sizes or {}).items():
            zf.getinfo(member).file_size = size
    return path


def meta_and_arrays(path: Path):
    with np.load(path, allow_pickle=False) as f:
        return json.loads(f["__meta__"].item()), {k: f[k] for k in f.files if k != "__meta__"}


def peak_bytes(fn) -> int:
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


def test_an_array_larger_than_the_model_allows_is_refused_before_it_is_read(tmp_path, good):
    meta, arrays = meta_and_arrays(good)
    meta["arrays"]["P.data"]["shape"] = [2_000_000]  # 16 MB of zeros for a model of 165 states
    bad = write_zip(tmp_path / "bad.npz", meta, arrays, huge=("P.data", 2_000_000))
    assert bad.stat().st_size < 100_000

    def load_it():
        with pytest.raises(FormatError, match=r"bad\.npz: corrupted \(array 'P\.data' declares 2,000,000 entries, "
                                              r"at most 27,225 for 165 states\)"):
            load(bad)

    assert peak_bytes(load_it) < 4_000_000


def test_a_zip_bomb_consistent_with_its_metadata_is_checked_without_allocating_it(tmp_path):
    n = 3100  # a model whose P may hold 9.6 million entries: a 72 MB P.data is within what it allows
    P = sp.diags([np.full(n - 1, 1.0)], [1], shape=(n, n), format="lil")
    P[n - 1, n - 1] = 1.0
    m = LMDP(sp.csr_matrix(P), np.r_[np.full(n - 1, -1.0), 0.0], np.r_[np.zeros(n - 1, bool), True])
    meta, arrays = meta_and_arrays(save(tmp_path / "chain", m))
    meta["arrays"]["P.data"]["shape"] = [9_000_000]
    bad = write_zip(tmp_path / "bomb.npz", meta, arrays, huge=("P.data", 9_000_000))
    assert bad.stat().st_size < 200_000  # 72 MB of arrays in a file of ~100 kB

    def load_it():
        with pytest.raises(FormatError, match=r"bomb\.npz: truncated or corrupted \(checksum mismatch; its arrays "
                                              r"declare [\d,]+ bytes in a file of [\d,]+, checked before reading"):
            load(bad)

    assert peak_bytes(load_it) < 16_000_000


@pytest.mark.parametrize("member, extra", [("rewards.npy", 2**40), ("rewards.npy", 8), ("__meta__.npy", 2**40)],
                         ids=["beyond-deflate", "beyond-header", "meta"])
def test_a_member_whose_declared_size_cannot_be_true_is_refused(tmp_path, good, member, extra):
    meta, arrays = meta_and_arrays(good)
    with zipfile.ZipFile(good) as zf:
        size = zf.getinfo(member).file_size
    bad = write_zip(tmp_path / "bad.npz", meta, arrays, sizes={member: size + extra})
    name = member[: -len(".npy")]
    with pytest.raises(FormatError, match=rf"bad\.npz: .*{name}.* declares {size + extra:,} bytes"):
        load(bad)


def test_oversized_metadata_is_refused(tmp_path, good):
    meta, arrays = meta_and_arrays(good)
    meta["padding"] = " " * 1_100_000  # 4.4 MB as a numpy unicode string
    bad = write_zip(tmp_path / "bad.npz", meta, arrays)
    with pytest.raises(FormatError, match=r"bad\.npz: corrupted \(__meta__ declares [\d,]+ bytes, more than"):
        load(bad)


@pytest.mark.parametrize("make", [
    lambda: small_model(transition_rewards=True),
    lambda: solve(GridWorld.named("paper").to_lmdp()),
    lambda: GridWorld.named("paper").to_mdp(slip=0.1),
    lambda: MultitaskLMDP(presolve(GridWorld.named("paper").to_lmdp())),
    lambda: MultitaskLMDP(presolve(GridWorld.named("paper").to_lmdp(), Truncated(margin=20))),
], ids=["lmdp", "solution", "mdp", "basis", "margin-basis"])
def test_the_streamed_checksum_is_the_checksum(tmp_path, monkeypatch, make):
    """Every file is checked by streaming (thresholds 0): good files load, and an array whose bytes
    changed is refused before any array is read."""
    monkeypatch.setattr(lio, "_STREAM_FIRST_BYTES", -1)
    monkeypatch.setattr(lio, "_STREAM_FIRST_RATIO", 0)
    obj = make()
    path = save(tmp_path / "x", obj)
    assert type(load(path)) is type(obj)
    meta, arrays = meta_and_arrays(path)
    name = max(arrays, key=lambda k: arrays[k].nbytes)
    arrays[name] = arrays[name].copy(order="K")
    arrays[name].reshape(-1, order="A")[0] += 1
    bad = write_zip(tmp_path / "bad.npz", meta, arrays)
    reads = []
    real = np.lib.npyio.NpzFile.__getitem__
    monkeypatch.setattr(np.lib.npyio.NpzFile, "__getitem__", lambda f, k: reads.append(k) or real(f, k))
    with pytest.raises(FormatError, match="checksum mismatch; .* checked before reading them"):
        load(bad)
    assert reads == ["__meta__"]


# ---------------------------------------------------------------------------- names that name no file
@pytest.mark.parametrize("name, message", [
    ("", "save: the file name is empty"),
    (".", "save: '.' names a folder, not a file"),
    ("..", "save: '..' names a folder, not a file"),
    ("/", "save: '/' names a folder, not a file"),
    ("out/", "save: 'out/' ends with a path separator; name a file in that folder, e.g. 'out/model.npz'"),
])
def test_a_name_that_is_no_file_is_a_one_line_error(tmp_path, monkeypatch, name, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError) as info:
        save(name, small_model())
    assert str(info.value) == message
    assert list(tmp_path.iterdir()) == []


def test_load_of_an_empty_name(tmp_path):
    with pytest.raises(ValueError, match="^load: the file name is empty$"):
        load("")


def test_an_unwritable_folder_is_named_as_given(tmp_path, monkeypatch):
    import tempfile as tf

    def refuse(*args, dir=None, prefix="", suffix="", **kw):
        raise PermissionError(errno.EACCES, "Permission denied", os.path.join(dir, prefix + "abcdefgh" + suffix))

    monkeypatch.setattr(tf, "mkstemp", refuse)
    with pytest.raises(PermissionError) as info:
        save(tmp_path / "x.npz", small_model())
    assert str(info.value) == f"[Errno {errno.EACCES}] Permission denied: '{tmp_path / 'x.npz'}'"
