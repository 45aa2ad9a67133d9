"""Save and load models, solutions and multitask bases: one versioned ``.npz`` file each.

``save(file, obj)`` writes an :class:`~lmdp.LMDP`, an :class:`~lmdp.MDP`, a
:class:`~lmdp.Solution`, a presolved :class:`~lmdp.Basis` or a :class:`~lmdp.MultitaskLMDP`
(with its basis, through the basis's public fields) and
``load(file)`` gives it back, rebuilt through its constructor so that the model is validated
again. The argument order, the ``.npz`` suffix that ``save`` appends and the ``compressed``
keyword are those of :func:`numpy.savez` and :func:`scipy.sparse.save_npz`.

File format (version 2)
-----------------------
A zip archive as written by :func:`numpy.savez_compressed` (or :func:`numpy.savez` with
``compressed=False``) whose members are plain ``.npy`` arrays - nothing is pickled, and
:func:`load` always reads with ``allow_pickle=False``.

- ``__meta__`` (the first member): a 0-d unicode array holding a JSON object such as
  ``{"format": "lmdp", "format_version": 2, "kind": "LMDP", "lmdp_version": "0.2.0",
  "attrs": {...}, "arrays": {"P.data": {"dtype": "<f8", "shape": [12], "order": "C"}, ...},
  "sha256": "..."}``. ``kind`` is one of :data:`KINDS`; ``attrs`` holds the scalars of the
  object (numbers, strings, booleans, null; a non-finite float is written as the string
  ``"inf"``, ``"-inf"`` or ``"nan"``); ``arrays`` lists every other member with its dtype
  (little endian), shape and memory order (``"C"``, or ``"F"`` for a Fortran-ordered array
  such as a basis from a sparse LU: kept, so that a loaded basis blends bit for bit as the
  saved one did).
- ``sha256``: the hex SHA-256 of the metadata without its ``sha256`` key as canonical JSON
  (``json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)`` in UTF-8),
  followed, for each array in sorted name order, by ``NUL name NUL dtype NUL shape NUL
  order NUL`` (UTF-8, the shape as comma-separated integers, NUL the byte 0) and the
  array's bytes in that memory order.
- The other members are the object's arrays. A sparse matrix ``X`` is stored as its CSR
  components ``X.data``, ``X.indices``, ``X.indptr`` and ``X.shape``, as in
  :func:`scipy.sparse.save_npz`; the members of a nested model are prefixed ``model.``.

By kind:

- ``LMDP``: ``P.*``, ``rewards`` (float64), ``terminal`` (bool), and ``R.*`` (the
  transition rewards) when it has them; attrs ``n_states``, ``temperature``,
  ``transition_rewards``.
- ``MDP``: ``P_stack.*`` (shape ``(S * A, S)``), ``R_stack``, ``terminal``; attrs
  ``n_states``, ``n_actions``, ``discount``.
- ``Solution``: ``model.*``, ``z``, ``V``, ``trace``; attrs ``model`` (the model's attrs),
  ``converged``, ``n_iter``, ``residual``, ``method``, ``seconds``, ``discount`` (null for
  first exit), ``underflow``.
- ``Basis``: ``model.*``, ``Q_T`` unless the tasks are the identity, and ``log_Z_N`` (dense)
  or its entries ``log_Z_N.indptr``, ``log_Z_N.indices``, ``log_Z_N.data`` (CSR by state,
  ``-inf`` elsewhere); attrs ``model``, ``identity``, ``n_tasks`` and ``basis``: the
  :class:`~lmdp.Basis` fields ``method``, ``tol``, ``converged``, ``unconverged``, ``sweeps``,
  ``entries``, ``seconds``, ``dask_workers``, ``strategy`` (``{"kind": "Exact", "method": ...}``
  or ``{"kind": "Truncated", "margin": ..., "radius": ...}``: a truncated basis is never loaded
  as an exact one) and ``storage`` (``"dense"`` or ``"entries"``). A basis kept on a Dask
  cluster is gathered and saved as a dense one.
- ``MultitaskLMDP``: as ``Basis``, with ``basis`` null (and no ``log_Z_N``) when it has none.
- Format version 1 (lmdp 0.1.0) stored a ``MultitaskLMDP``'s basis as attrs ``presolved``,
  ``truncated``, ``storage`` and ``info`` (``method``, ``seconds``, ``n_tasks``,
  ``memory_bytes``, ``converged``, ``entries``); such files still load (the strategy is read
  from ``info.method``; ``tol``, ``sweeps`` and, for an unconverged basis, ``unconverged``
  were not recorded and load as None).

Compressed by default, as :func:`scipy.sparse.save_npz`: measured on a 300 x 300 open grid,
deflate shrinks the model 10-fold (6.6 MB to 0.7 MB) and its solution 4-fold (8.0 to 1.9
MB) - transition matrices repeat few probabilities on regular index patterns - and a
60-task basis 4.5-fold, for a save of 0.14 s instead of 0.02 s and about the same load
time. ``compressed=False`` is the faster choice for large dense bases. :func:`load` reads
either.

Writes are atomic: the archive goes to a temporary file ``.{name}.{pid}.{random}.tmp`` in the
target's folder, is fsynced and renamed over the target, so an interrupted or failed save
(an exception, Ctrl-C, SIGTERM) leaves the previous file intact and no temporary file behind;
a temporary that a killed save (SIGKILL) left is removed by the next save to the same path
once its process is gone (see :mod:`lmdp._files`). Loads check, in this order: that the file
is a zip archive, the ``__meta__`` entry (its declared size and header first), ``format``,
``format_version`` (a newer one is refused with both versions named), ``kind``, the list of
arrays; then, before any array is read, each array's declared shape against what the attrs
allow (``n_states`` fixes ``rewards`` and bounds ``P.data``, for instance), its zip member's
declared sizes (stored, or no more than deflate can expand) and its header against the
metadata and the member's size; a file whose arrays declare more than 64 MiB and 20 times
the file's size has its checksum verified by streaming before anything is allocated (a small
crafted file cannot make a load take gigabytes); then the arrays are read, and the checksum,
the shapes each kind needs and finally the object's own validation are checked. Every failure
is a :class:`FormatError` naming the file.

Examples
--------
>>> import pathlib, tempfile
>>> import lmdp
>>> from lmdp.io import load, save
>>> sol = lmdp.solve(lmdp.GridWorld.named("paper").to_lmdp())
>>> with tempfile.TemporaryDirectory() as folder:
...     path = save(pathlib.Path(folder) / "paper", sol)
...     back = load(path)
>>> path.name, type(back).__name__, back.method
('paper.npz', 'Solution', 'stable')
>>> bool((back.V == sol.V).all() and (back.model.P != sol.model.P).nnz == 0)
True
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ._files import atomic_write_binary
from .mdp import MDP
from .model import LMDP
from .basis import Basis, Exact, SparseLogBasis, Truncated
from .multitask import MultitaskLMDP
from .solve import Solution

__all__ = ["FORMAT_VERSION", "FormatError", "KINDS", "load", "save"]

#: The ``format`` entry of every lmdp file.
FORMAT = "lmdp"
#: The format version this module writes; it reads this one and older.
FORMAT_VERSION = 2
#: The kinds of object a file can hold, by class name.
KINDS = ("LMDP", "MDP", "Solution", "Basis", "MultitaskLMDP")
#: The archive member that holds the JSON metadata.
META = "__meta__"

_CLASSES = {"LMDP": LMDP, "MDP": MDP, "Solution": Solution, "Basis": Basis, "MultitaskLMDP": MultitaskLMDP}
#: What reading a damaged archive raises, from zipfile, zlib and numpy.lib.format.
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, KeyError, IndexError, TypeError,
                struct.error, UnicodeDecodeError, OverflowError, NotImplementedError, SyntaxError, tokenize.TokenError,
                RuntimeError, MemoryError)  # RuntimeError: zip "encrypted" flag, RecursionError (nested JSON)
#: Most bytes the ``__meta__`` member may hold (what save writes is a few kB).
_META_MAX_BYTES = 4 << 20
#: Most bytes deflate gives back per compressed byte (zlib's limit is about 1032), with some slack.
_DEFLATE_MAX_RATIO = 1032
#: A file whose arrays declare more bytes than this in all, and more than ``_STREAM_FIRST_RATIO``
#: times the file's size, has its checksum verified by streaming its members through the hash
#: before any array is allocated.
_STREAM_FIRST_BYTES = 64 << 20
_STREAM_FIRST_RATIO = 20
_ARTICLE = {"LMDP": "an", "MDP": "an", "Solution": "a", "Basis": "a", "MultitaskLMDP": "a"}
_DTYPES = {"f8": ("<f8",), "int": ("<i4", "<i8"), "bool": ("|b1",)}


from .errors import FormatError  # noqa: E402,F401  (defined in lmdp.errors; lmdp.io.FormatError still works)


# ---------------------------------------------------------------------------- save
def save(file: str | os.PathLike, obj: LMDP | MDP | Solution | Basis | MultitaskLMDP, *, compressed: bool = True) -> Path:
    """Save an LMDP, MDP, Solution, Basis or MultitaskLMDP to a ``.npz`` file, atomically.

    Parameters
    ----------
    file : str or os.PathLike
        Where to write; ``.npz`` is appended when the name lacks it (as :func:`numpy.savez`
        does). Missing folders are created; an existing file is replaced.
    obj : LMDP, MDP, Solution, Basis or MultitaskLMDP
        What to save. A :class:`~lmdp.MultitaskLMDP` is saved with its :class:`~lmdp.Basis`
        (``log Z_N`` and how it was obtained) when it has one; a basis kept on a Dask cluster
        is gathered first.
    compressed : bool, optional
        Deflate the arrays (:func:`numpy.savez_compressed`, the default) or store them
        (:func:`numpy.savez`: larger files, faster saves; see the module notes).

    Returns
    -------
    pathlib.Path
        The path written (with the ``.npz`` suffix).

    Raises
    ------
    TypeError
        For an object of another type, or a file object instead of a path.
    ValueError
        For a name that names no file (empty, ``.``, ``..``, ``/``, or ending in a path
        separator). (A :class:`~lmdp.Basis` is checked when it is made: an incomplete one
        cannot be saved because it cannot exist.)

    Notes
    -----
    The archive is written to a temporary file in the same folder, fsynced and renamed over
    ``file`` (:func:`os.replace`): an interrupted or failed save (SIGTERM included) leaves the
    previous file as it was and removes the temporary one; an error names ``file``, not the
    temporary. See the module notes for the format.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> import lmdp
    >>> from lmdp.io import load, save
    >>> model = lmdp.GridWorld.named("paper").to_lmdp()
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = save(pathlib.Path(folder) / "paper.npz", model)
    ...     back = load(path, kind="LMDP")
    >>> back.n_states == model.n_states, bool((back.rewards == model.rewards).all())
    (True, True)
    """
    if isinstance(file, (LMDP, MDP, Solution, Basis, MultitaskLMDP)) and isinstance(obj, (str, os.PathLike)):
        raise TypeError("lmdp.save(file, obj): the file comes first, as in numpy.save and scipy.sparse.save_npz")
    path = _as_path(file, "save")
    _check_name(file, path, "save")
    if not path.name.endswith(".npz"):
        path = path.with_name(path.name + ".npz")
    kind, attrs, arrays = _encode(obj)
    from ._version import __version__

    arrays = {name: _canonical(a) for name, a in arrays.items()}
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "lmdp_version": __version__,
        "attrs": attrs,
        "arrays": {name: {"dtype": a.dtype.str, "shape": list(a.shape), "order": _order(a)}
                   for name, a in sorted(arrays.items())},
    }
    meta["sha256"] = _checksum(meta, arrays)
    members = {META: np.array(json.dumps(meta, indent=1, allow_nan=False)), **arrays}
    return atomic_write_binary(path, lambda f: _write_npz(f, members, compressed))


def _write_npz(f, members: dict[str, np.ndarray], compressed: bool) -> None:
    """Write the archive to the open binary file ``f`` (a seam for the atomic-write tests)."""
    (np.savez_compressed if compressed else np.savez)(f, **members)


def _as_path(file, what: str) -> Path:
    if isinstance(file, (str, os.PathLike)):
        return Path(file)
    raise TypeError(
        f"{what}: file must be a str or os.PathLike, got {type(file).__name__} "
        "(file objects are not supported: saves are atomic renames of a file next to the target)"
    )


def _check_name(file, path: Path, what: str) -> None:
    """Refuse a file name that names no file: empty, ``.``, ``..``, ``/`` or ending in a separator."""
    text = os.fspath(file)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if text == "":
        raise ValueError(f"{what}: the file name is empty")
    if path.name in ("", ".", ".."):
        raise ValueError(f"{what}: {text!r} names a folder, not a file")
    if text.endswith(("/", os.sep)) or (os.altsep and text.endswith(os.altsep)):
        raise ValueError(f"{what}: {text!r} ends with a path separator; name a file in that folder, "
                         f"e.g. {text + 'model.npz'!r}")


def _canonical(a) -> np.ndarray:
    """``a`` C- or Fortran-contiguous and little endian (a view where it already is)."""
    a = np.asarray(a)
    if not (a.flags.c_contiguous or a.flags.f_contiguous):
        a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return a


def _float(x) -> float | str:
    """A JSON-safe float: non-finite values as the strings ``inf``, ``-inf`` and ``nan``."""
    x = float(x)
    if math.isfinite(x):
        return x
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def _csr(arrays: dict, name: str, M: sp.csr_matrix) -> None:
    arrays[f"{name}.data"] = M.data
    arrays[f"{name}.indices"] = M.indices
    arrays[f"{name}.indptr"] = M.indptr
    arrays[f"{name}.shape"] = np.array(M.shape, dtype=np.int64)


def _encode_lmdp(m: LMDP, prefix: str, arrays: dict) -> dict:
    _csr(arrays, prefix + "P", m.P)
    arrays[prefix + "rewards"] = m.rewards
    arrays[prefix + "terminal"] = m.terminal
    if m.transition_rewards is not None:
        _csr(arrays, prefix + "R", m.transition_rewards)
    return {"n_states": int(m.n_states), "temperature": _float(m.temperature),
            "transition_rewards": m.transition_rewards is not None}


def _encode(obj) -> tuple[str, dict, dict]:
    arrays: dict[str, np.ndarray] = {}
    if isinstance(obj, Solution):
        attrs = {
            "model": _encode_lmdp(obj.model, "model.", arrays),
            "converged": bool(obj.converged),
            "n_iter": int(obj.n_iter),
            "residual": _float(obj.residual),
            "method": str(obj.method),
            "seconds": _float(obj.seconds),
            "discount": None if obj.discount is None else _float(obj.discount),
            "underflow": int(obj.underflow),
        }
        arrays["z"] = np.asarray(obj.z, dtype=np.float64)
        arrays["V"] = np.asarray(obj.V, dtype=np.float64)
        arrays["trace"] = np.asarray(obj.trace, dtype=np.float64)
        return "Solution", attrs, arrays
    if isinstance(obj, MultitaskLMDP):
        attrs = _encode_tasks(obj.model, None if obj.identity else obj.Q_T, arrays)
        attrs["basis"] = None if obj.basis is None else _encode_basis(obj.basis, arrays)
        return "MultitaskLMDP", attrs, arrays
    if isinstance(obj, Basis):
        attrs = _encode_tasks(obj.model, obj.Q_T, arrays)
        attrs["basis"] = _encode_basis(obj, arrays)
        return "Basis", attrs, arrays
    if isinstance(obj, LMDP):
        return "LMDP", _encode_lmdp(obj, "", arrays), arrays
    if isinstance(obj, MDP):
        _csr(arrays, "P_stack", obj.P_stack)
        arrays["R_stack"] = np.asarray(obj.R_stack, dtype=np.float64)
        arrays["terminal"] = obj.terminal
        attrs = {"n_states": int(obj.n_states), "n_actions": int(obj.n_actions), "discount": _float(obj.discount)}
        return "MDP", attrs, arrays
    raise TypeError(f"lmdp.save saves {', '.join(KINDS)}; got {type(obj).__name__}")


def _encode_tasks(model: LMDP, Q_T: np.ndarray | None, arrays: dict) -> dict:
    """The model and the tasks of a basis (``Q_T`` None: the identity)."""
    attrs = {"model": _encode_lmdp(model, "model.", arrays), "identity": Q_T is None,
             "n_tasks": int(model.T.size if Q_T is None else Q_T.shape[1])}
    if Q_T is not None:
        arrays["Q_T"] = np.asarray(Q_T, dtype=np.float64)
    return attrs


def _encode_basis(b: Basis, arrays: dict) -> dict:
    """A basis's ``log Z_N`` (dense, or its entries) and, as attrs, its public fields."""
    L = b.log_Z_N
    if isinstance(L, SparseLogBasis):  # a truncated basis: its entries, row by row (CSR), -inf elsewhere
        arrays["log_Z_N.indptr"] = L.indptr
        arrays["log_Z_N.indices"] = L.indices
        arrays["log_Z_N.data"] = L.data
    else:
        arrays["log_Z_N"] = b.toarray()  # a basis on a cluster comes back here
    st = b.strategy
    strategy = ({"kind": "Truncated", "margin": _json_value(st.margin), "radius": st.radius}
                if isinstance(st, Truncated) else {"kind": "Exact", "method": st.method})
    return {"storage": "entries" if isinstance(L, SparseLogBasis) else "dense", "strategy": strategy,
            **{name: _json_value(getattr(b, name)) for name in _BASIS_FIELDS}}


#: The scalar fields of a Basis a file keeps, with their types (``?``: may be null).
_BASIS_FIELDS = {"method": "str", "tol": "float?", "converged": "bool", "unconverged": "int?", "sweeps": "int?",
                 "entries": "int", "seconds": "float", "dask_workers": "int?"}


def _json_value(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _float(v)
    if v is None or isinstance(v, str):
        return v
    raise TypeError(f"cannot store a {type(v).__name__} in the metadata")


def _dumps_canonical(meta: dict) -> bytes:
    body = {k: v for k, v in meta.items() if k != "sha256"}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _order(a: np.ndarray) -> str:
    """The memory order numpy.lib.format writes ``a`` in."""
    return "F" if a.flags.f_contiguous and not a.flags.c_contiguous else "C"


def _array_tag(name: str, dtype: str, shape, order: str) -> bytes:
    """What the checksum hashes before an array's bytes."""
    return b"\0" + f"{name}\0{dtype}\0{','.join(map(str, shape))}\0{order}\0".encode("utf-8")


def _checksum(meta: dict, arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256(_dumps_canonical(meta))
    for name in sorted(arrays):
        a = arrays[name]
        order = _order(a)
        h.update(_array_tag(name, a.dtype.str, a.shape, order))
        flat = np.ascontiguousarray(a.T if order == "F" else a)  # a view: the memory as it is
        h.update(flat.reshape(-1).view(np.uint8))
    return h.hexdigest()


# ---------------------------------------------------------------------------- load
def load(file: str | os.PathLike, *, kind: str | type | None = None) -> LMDP | MDP | Solution | Basis | MultitaskLMDP:
    """Load what :func:`save` wrote, validating the file and the object.

    Parameters
    ----------
    file : str or os.PathLike
        The ``.npz`` file (taken as given: no suffix is appended, as in :func:`numpy.load`).
    kind : {"LMDP", "MDP", "Solution", "Basis", "MultitaskLMDP"} or one of those classes, optional
        The kind expected; a file holding another kind raises :class:`FormatError`.
        Default: whatever the file holds.

    Returns
    -------
    LMDP, MDP, Solution, Basis or MultitaskLMDP
        Rebuilt through its constructor (a model and a basis are validated again). A loaded
        MultitaskLMDP that was saved with a basis has it: ``solve_task`` works at once and
        gives what the saved one gave. Files of format version 1 load as well.

    Raises
    ------
    FormatError
        When the file is not an lmdp file (not a zip archive, a foreign ``.npz`` without the
        ``__meta__`` entry, another ``format``), was written by a newer lmdp (a higher
        ``format_version``), is truncated or corrupted (a damaged archive, arrays missing or
        of the wrong dtype or shape, a checksum mismatch), holds another kind than ``kind``,
        or holds an object that no longer validates. The message names the file; the
        underlying error, if any, is chained.
    FileNotFoundError
        When there is no such file.
    ValueError
        For an unknown ``kind`` or an empty file name.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> import lmdp
    >>> from lmdp.io import FormatError, load, save
    >>> grid = lmdp.GridWorld.named("paper")
    >>> mt = lmdp.MultitaskLMDP(lmdp.presolve(grid.to_lmdp()))
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = save(pathlib.Path(folder) / "basis", mt)
    ...     back = load(path, kind=lmdp.MultitaskLMDP)
    ...     try:
    ...         load(path, kind="LMDP")
    ...     except FormatError as exc:
    ...         print(str(exc).split(": ", 1)[1])
    holds a MultitaskLMDP, not an LMDP
    >>> r_T = grid.to_lmdp().rewards[grid.to_lmdp().T]
    >>> bool((back.solve_task(r_T).V == mt.solve_task(r_T).V).all())
    True
    """
    want = _kind_name(kind)
    path = _as_path(file, "load")
    if os.fspath(file) in ("", b""):
        raise ValueError("load: the file name is empty")
    with open(path, "rb") as fh:
        head = fh.read(8)
        size = os.fstat(fh.fileno()).st_size
    _check_magic(path, head)
    try:
        npz = np.load(path, allow_pickle=False)
    except _READ_ERRORS as exc:
        raise FormatError(f"{path}: truncated or corrupted zip archive ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):  # not reachable after the magic check; kept for safety
        raise FormatError(f"{path}: not an lmdp file (not a .npz archive)")
    with npz:
        try:
            meta, arrays = _read(path, npz, want, size)
        except FormatError:
            raise
        except _READ_ERRORS as exc:
            raise FormatError(f"{path}: truncated or corrupted ({type(exc).__name__}: {exc})") from exc
    if not _checksum_ok(meta, arrays):
        raise FormatError(f"{path}: truncated or corrupted (checksum mismatch)")
    reader = _Reader(path, meta["attrs"], arrays, version=meta["format_version"])
    try:
        obj = _DECODERS[meta["kind"]](reader)
        reader.finish()
    except FormatError:
        raise
    except _READ_ERRORS as exc:  # metadata that passed the checksum but not the decoder's reading
        raise FormatError(f"{path}: corrupted metadata ({type(exc).__name__}: {exc})") from exc
    return obj


def _kind_name(kind) -> str | None:
    if kind is None:
        return None
    for name, cls in _CLASSES.items():
        if kind is cls or kind == name:
            return name
    raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(KINDS)} (or the class itself)")


def _check_magic(path: Path, head: bytes) -> None:
    if not head:
        raise FormatError(f"{path}: not an lmdp file (the file is empty)")
    if head.startswith(b"\x93NUMPY"):
        raise FormatError(f"{path}: not an lmdp file (a NumPy .npy array file, not an lmdp .npz archive)")
    if not head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise FormatError(f"{path}: not an lmdp file (not a .npz zip archive)")


def _read(path: Path, npz, want: str | None, size: int) -> tuple[dict, dict[str, np.ndarray]]:
    """The metadata and the arrays, every declared size checked before anything is allocated."""
    names = set(npz.files)
    if META not in names:
        listing = ", ".join(sorted(names)[:8]) or "none"
        raise FormatError(f"{path}: not an lmdp file (no {META} entry; arrays: {listing})")
    meta = _read_meta(path, npz, size)
    listed = meta["arrays"]
    present = names - {META}
    missing = sorted(set(listed) - present)
    if missing:
        raise FormatError(f"{path}: truncated or corrupted (arrays missing: {', '.join(missing[:8])})")
    extra = sorted(present - set(listed))
    if extra:
        raise FormatError(f"{path}: corrupted (arrays not in the metadata: {', '.join(extra[:8])})")
    kind = meta["kind"]
    if want is not None and kind != want:
        raise FormatError(f"{path}: holds {_ARTICLE[kind]} {kind}, not {_ARTICLE[want]} {want}")
    zf = npz.zip
    members = set(zf.namelist())
    bounds, shapes = _bounds(meta)
    layout, total = {}, 0
    for name in sorted(listed):
        spec = listed[name]
        member = name + ".npy"
        if member not in members:
            raise FormatError(f"{path}: corrupted (array {name!r} is not a .npy member)")
        if name in shapes and tuple(spec["shape"]) != shapes[name]:
            raise FormatError(f"{path}: corrupted (array {name!r} has shape {tuple(spec['shape'])}, "
                              f"expected {shapes[name]})")
        if name in bounds and math.prod(spec["shape"]) > bounds[name][0]:
            raise FormatError(f"{path}: corrupted (array {name!r} declares {math.prod(spec['shape']):,} entries, "
                              f"{bounds[name][1]})")
        info = _check_member(path, zf, member, name, size)
        layout[name] = _check_header(path, zf, member, name, spec)
        total += info.file_size
    if total > _STREAM_FIRST_BYTES and total > _STREAM_FIRST_RATIO * size and \
            not _streamed_checksum_ok(meta, zf, layout):
        raise FormatError(f"{path}: truncated or corrupted (checksum mismatch; its arrays declare {total:,} bytes "
                          f"in a file of {size:,}, checked before reading them)")
    arrays = {}
    for name in sorted(listed):
        spec = listed[name]
        a = npz[name]
        if not isinstance(a, np.ndarray) or a.dtype.str != spec["dtype"] or list(a.shape) != spec["shape"] \
                or _order(a) != spec["order"]:
            raise FormatError(f"{path}: corrupted (array {name!r} does not match its header)")
        arrays[name] = a
    return meta, arrays


def _read_meta(path: Path, npz, size: int) -> dict:
    member = META + ".npy"
    if member not in npz.zip.namelist():
        raise FormatError(f"{path}: not an lmdp file ({META} is not a JSON string)")
    info = _check_member(path, npz.zip, member, META, size)
    if info.file_size > _META_MAX_BYTES:
        raise FormatError(f"{path}: corrupted ({META} declares {info.file_size:,} bytes, more than the "
                          f"{_META_MAX_BYTES:,} of any lmdp metadata)")
    try:
        shape, _, dtype, _ = _npy_header(npz.zip, member)
    except ValueError as exc:
        raise FormatError(f"{path}: corrupted ({META}: {exc})") from exc
    if dtype.kind != "U" or shape != ():
        raise FormatError(f"{path}: not an lmdp file ({META} is not a JSON string)")
    raw = npz[META]
    if not isinstance(raw, np.ndarray) or raw.dtype.kind != "U" or raw.ndim != 0:
        raise FormatError(f"{path}: not an lmdp file ({META} is not a JSON string)")
    try:
        meta = json.loads(raw.item())
    except ValueError as exc:
        raise FormatError(f"{path}: corrupted metadata (invalid JSON: {exc})") from exc
    if not isinstance(meta, dict):
        raise FormatError(f"{path}: corrupted metadata (not a JSON object)")
    if meta.get("format") != FORMAT:
        raise FormatError(f"{path}: not an lmdp file (format {meta.get('format')!r}, expected {FORMAT!r})")
    version = meta.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise FormatError(f"{path}: corrupted metadata (format_version {version!r})")
    if version > FORMAT_VERSION:
        from ._version import __version__

        raise FormatError(
            f"{path}: written in format version {version} (by lmdp {meta.get('lmdp_version', '?')}); this lmdp "
            f"{__version__} reads format version {FORMAT_VERSION} and older: upgrade lmdp to load it"
        )
    kind = meta.get("kind")
    if kind not in KINDS:
        raise FormatError(f"{path}: unknown kind {kind!r} (this lmdp loads {', '.join(KINDS)})")
    arrays, attrs, digest = meta.get("arrays"), meta.get("attrs"), meta.get("sha256")
    if not isinstance(attrs, dict) or not isinstance(digest, str) or not isinstance(arrays, dict) or not all(
        isinstance(s, dict) and isinstance(s.get("dtype"), str) and isinstance(s.get("shape"), list)
        and s.get("order") in ("C", "F")
        and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in s["shape"])
        for s in arrays.values()
    ):
        raise FormatError(f"{path}: corrupted metadata (attrs, arrays or sha256 malformed)")
    return meta


def _check_member(path: Path, zf: zipfile.ZipFile, member: str, name: str, size: int) -> zipfile.ZipInfo:
    """Refuse a zip member whose declared sizes cannot be true, before decompressing any of it."""
    info = zf.getinfo(member)
    if info.compress_type == zipfile.ZIP_STORED:
        if info.compress_size != info.file_size:
            raise FormatError(f"{path}: corrupted (array {name!r}: its stored member declares {info.file_size:,} "
                              f"bytes in {info.compress_size:,})")
    elif info.compress_type == zipfile.ZIP_DEFLATED:
        if info.file_size > _DEFLATE_MAX_RATIO * info.compress_size + 1024:
            raise FormatError(f"{path}: corrupted (array {name!r}: its member declares {info.file_size:,} bytes "
                              f"from {info.compress_size:,} compressed ones, more than deflate can give)")
    else:
        raise FormatError(f"{path}: not an lmdp file (array {name!r} uses zip compression method "
                          f"{info.compress_type}; lmdp files are stored or deflated)")
    if info.header_offset + info.compress_size > size:
        raise FormatError(f"{path}: truncated or corrupted (array {name!r} ends past the end of the file)")
    return info


def _npy_header(zf: zipfile.ZipFile, member: str) -> tuple[tuple, bool, np.dtype, int]:
    """The shape, Fortran flag, dtype and header length of a .npy member, reading only its header."""
    fmt = np.lib.format
    with zf.open(member) as fh:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh)
        else:
            raise ValueError(f".npy version {version}")
        return shape, fortran, dtype, fh.tell()


def _check_header(path: Path, zf: zipfile.ZipFile, member: str, name: str, spec: dict) -> tuple[int, int]:
    """Compare a member's .npy header with the metadata and with the member's size before numpy
    allocates the array; the header's length and the array's bytes."""
    try:
        shape, fortran, dtype, header = _npy_header(zf, member)
    except ValueError as exc:
        if str(exc).startswith(".npy version"):
            raise FormatError(f"{path}: corrupted (array {name!r} has {exc})") from exc
        raise
    if dtype.hasobject:
        raise FormatError(f"{path}: not an lmdp file (array {name!r} holds Python objects)")
    order = "F" if fortran else "C"
    if dtype.str != spec["dtype"] or list(shape) != spec["shape"] or order != spec["order"]:
        raise FormatError(
            f"{path}: corrupted (array {name!r} is {dtype.str} {tuple(shape)} in {order} order, "
            f"the metadata says {spec['dtype']} {tuple(spec['shape'])} in {spec['order']} order)"
        )
    nbytes = math.prod(shape) * dtype.itemsize
    stored = zf.getinfo(member).file_size
    if header + nbytes > stored:
        raise FormatError(f"{path}: truncated or corrupted (array {name!r} is larger than its archive member)")
    if header + nbytes < stored:
        raise FormatError(f"{path}: corrupted (array {name!r}: its member declares {stored:,} bytes, its header "
                          f"{header + nbytes:,})")
    return header, nbytes


def _bounds(meta: dict) -> tuple[dict[str, tuple[int, str]], dict[str, tuple[int, ...]]]:
    """What the attrs say of each array's size (states, actions, tasks): the most entries it may
    have, with the reason in words, and, for the arrays whose shape they fix, that shape. Arrays
    without such a bound, and attrs that are malformed (the decoder names them), are left out."""
    out: dict[str, tuple[int, str]] = {}
    exact: dict[str, tuple[int, ...]] = {}

    def count(attrs, key):
        v = attrs.get(key) if isinstance(attrs, dict) else None
        return v if isinstance(v, int) and not isinstance(v, bool) and v >= 1 else None

    def bound(names, n, why, fixed=False):
        for name in names:
            out[name] = (n, f"at most {n:,} for {why}")
            if fixed:
                exact[name] = (n,)

    def lmdp(attrs, prefix):
        n = count(attrs, "n_states")
        if n is not None:
            for m in ("P", "R"):
                bound([f"{prefix}{m}.shape"], 2, "a sparse matrix's shape", True)
                bound([f"{prefix}{m}.indptr"], n + 1, f"{n:,} states", True)
                bound([f"{prefix}{m}.data", f"{prefix}{m}.indices"], n * n, f"{n:,} states")
            bound([prefix + "rewards", prefix + "terminal"], n, f"{n:,} states", True)
        return n

    kind, attrs = meta["kind"], meta["attrs"]
    if kind == "LMDP":
        lmdp(attrs, "")
    elif kind == "Solution":
        n = lmdp(attrs.get("model"), "model.")
        if n is not None:
            bound(["z", "V"], n, f"{n:,} states", True)
        k = attrs.get("n_iter")
        if isinstance(k, int) and not isinstance(k, bool) and k >= 0:
            bound(["trace"], k, f"{k:,} iterations")  # one convergence measure per iteration at most
    elif kind in ("MultitaskLMDP", "Basis"):
        n, K = lmdp(attrs.get("model"), "model."), count(attrs, "n_tasks")
        if n is not None and K is not None:
            why = f"{n:,} states and {K:,} tasks"
            bound(["Q_T", "log_Z_N", "log_Z_N.data", "log_Z_N.indices"], n * K, why)
            bound(["log_Z_N.indptr"], n + 1, f"{n:,} states")  # n + 1 is an upper bound: non-terminal states
    elif kind == "MDP":
        S, A = count(attrs, "n_states"), count(attrs, "n_actions")
        if S is not None and A is not None:
            why = f"{S:,} states and {A:,} actions"
            bound(["P_stack.shape"], 2, "a sparse matrix's shape", True)
            bound(["P_stack.indptr"], S * A + 1, why, True)
            bound(["P_stack.data", "P_stack.indices", "R_stack"], S * A * S, why)
            bound(["terminal"], S, f"{S:,} states", True)
    return out, exact


def _streamed_checksum_ok(meta: dict, zf: zipfile.ZipFile, layout: dict[str, tuple[int, int]]) -> bool:
    """The checksum of the members' bytes as they stream out of the archive, holding 1 MiB at a time."""
    try:
        h = hashlib.sha256(_dumps_canonical(meta))
    except (TypeError, ValueError):
        return False
    listed = meta["arrays"]
    for name in sorted(listed):
        spec = listed[name]
        header, left = layout[name]
        h.update(_array_tag(name, spec["dtype"], spec["shape"], spec["order"]))
        with zf.open(name + ".npy") as fh:
            fh.read(header)
            while left:
                chunk = fh.read(min(left, 1 << 20))
                if not chunk:
                    return False
                h.update(chunk)
                left -= len(chunk)
    return h.hexdigest() == meta["sha256"]


def _checksum_ok(meta: dict, arrays: dict) -> bool:
    try:
        return _checksum(meta, arrays) == meta["sha256"]
    except (TypeError, ValueError):  # metadata that cannot be canonical JSON: not what save wrote
        return False


class _Reader:
    """The attrs and arrays of one object in a file, checked as the decoders take them."""

    def __init__(self, path: Path, attrs: dict, arrays: dict, prefix: str = "", used: set | None = None,
                 version: int = FORMAT_VERSION, where: str | None = None):
        self.path, self.attrs, self.arrays, self.prefix, self.version = path, attrs, arrays, prefix, version
        self.where = prefix if where is None else where  # the attrs' path in messages
        self.used = set() if used is None else used

    def fail(self, problem: str) -> FormatError:
        return FormatError(f"{self.path}: {problem}")

    def sub(self, name: str, *, arrays: bool = True) -> _Reader:
        """The reader of the nested attrs ``name``: of a nested object whose arrays are prefixed
        ``name.`` (a model), or, with ``arrays=False``, of more attrs of this object."""
        attrs = self.attrs.get(name)
        if not isinstance(attrs, dict):
            raise self.fail(f"corrupted metadata (attrs.{self.where}{name} missing)")
        prefix = f"{self.prefix}{name}." if arrays else self.prefix
        return _Reader(self.path, attrs, self.arrays, prefix, self.used, self.version, f"{self.where}{name}.")

    def attr(self, name: str, typ: str, *, lo=None, nullable: bool = False):
        where = f"attrs.{self.where}{name}"
        if name not in self.attrs:
            raise self.fail(f"corrupted metadata ({where} missing)")
        v = self.attrs[name]
        if v is None and nullable:
            return None
        ok = {
            "int": isinstance(v, int) and not isinstance(v, bool),
            "bool": isinstance(v, bool),
            "str": isinstance(v, str),
            "float": (isinstance(v, (int, float)) and not isinstance(v, bool)) or v in ("inf", "-inf", "nan"),
        }[typ]
        if not ok:
            raise self.fail(f"corrupted metadata ({where} is {v!r}, expected a {typ})")
        if typ == "float":
            v = float(v)
        if lo is not None and not v >= lo:
            raise self.fail(f"corrupted metadata ({where} is {v!r}, expected >= {lo})")
        return v

    def has(self, name: str) -> bool:
        return self.prefix + name in self.arrays

    def array(self, name: str, dtype: str, shape: tuple | None) -> np.ndarray:
        key = self.prefix + name
        if key not in self.arrays:
            raise self.fail(f"truncated or corrupted (array {key!r} missing)")
        a = self.arrays[key]
        self.used.add(key)
        if a.dtype.str not in _DTYPES[dtype]:
            raise self.fail(f"corrupted (array {key!r} has dtype {a.dtype.str}, expected {' or '.join(_DTYPES[dtype])})")
        if shape is not None and (a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape))):
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise self.fail(f"corrupted (array {key!r} has shape {a.shape}, expected {want})")
        return a

    def csr(self, name: str, shape: tuple[int, int]) -> sp.csr_matrix:
        stored = self.array(f"{name}.shape", "int", (2,))
        if tuple(int(s) for s in stored) != shape:
            raise self.fail(f"corrupted (sparse matrix {self.prefix}{name} has shape {tuple(int(x) for x in stored)}, "
                            f"expected {shape})")
        data = self.array(f"{name}.data", "f8", (None,))
        indices = self.array(f"{name}.indices", "int", (data.size,))
        indptr = self.array(f"{name}.indptr", "int", (shape[0] + 1,))
        try:
            M = sp.csr_matrix((data, indices, indptr), shape=shape)
            M.check_format(full_check=True)
        except ValueError as exc:
            raise self.fail(f"corrupted (sparse matrix {self.prefix}{name}: {exc})") from exc
        return M

    def build(self, what: str, make):
        try:
            return make()
        except (TypeError, ValueError) as exc:
            raise self.fail(f"the stored {what} does not validate: {exc}") from exc

    def finish(self) -> None:
        unused = sorted(set(self.arrays) - self.used)
        if unused:
            raise self.fail(f"corrupted (arrays this kind does not have: {', '.join(unused[:8])})")


def _decode_lmdp(r: _Reader) -> LMDP:
    n = r.attr("n_states", "int", lo=1)
    temperature = r.attr("temperature", "float")
    has_R = r.attr("transition_rewards", "bool")
    P = r.csr("P", (n, n))
    rewards = r.array("rewards", "f8", (n,))
    terminal = r.array("terminal", "bool", (n,))
    R = r.csr("R", (n, n)) if has_R else None
    return r.build("LMDP", lambda: LMDP(P, rewards, terminal, temperature=temperature, transition_rewards=R))


def _decode_mdp(r: _Reader) -> MDP:
    S = r.attr("n_states", "int", lo=1)
    A = r.attr("n_actions", "int", lo=1)
    discount = r.attr("discount", "float")
    P_stack = r.csr("P_stack", (S * A, S))
    R_stack = r.array("R_stack", "f8", (P_stack.nnz,))
    terminal = r.array("terminal", "bool", (S,))
    R_full = sp.csr_matrix((R_stack, P_stack.indices, P_stack.indptr), shape=P_stack.shape)
    P = [P_stack[a::A].tocsr() for a in range(A)]
    R = [R_full[a::A].tocsr() for a in range(A)]  # per transition: exactly the stored R_stack
    return r.build("MDP", lambda: MDP(P, R, terminal, discount=discount))


def _decode_solution(r: _Reader) -> Solution:
    model = _decode_lmdp(r.sub("model"))
    n = model.n_states
    z = r.array("z", "f8", (n,))
    V = r.array("V", "f8", (n,))
    trace = r.array("trace", "f8", (None,))
    n_iter = r.attr("n_iter", "int", lo=0)
    if trace.size > n_iter:
        raise r.fail(f"corrupted (array 'trace' has {trace.size} entries, more than the {n_iter} iterations)")
    trace.setflags(write=False)
    discount = r.attr("discount", "float", nullable=True)
    if discount is not None and not 0.0 < discount <= 1.0:
        raise r.fail(f"corrupted metadata (attrs.discount is {discount!r})")
    for a in (z, V):
        a.setflags(write=False)
    return Solution(
        model=model, z=z, V=V, converged=r.attr("converged", "bool"), n_iter=n_iter,
        residual=r.attr("residual", "float"), trace=trace, method=r.attr("method", "str"),
        seconds=r.attr("seconds", "float"), discount=discount, underflow=r.attr("underflow", "int", lo=0),
    )


def _decode_tasks(r: _Reader) -> tuple[LMDP, np.ndarray | None, int]:
    """The model and the tasks of a basis file (``Q_T`` None: the identity) and ``K``."""
    model = _decode_lmdp(r.sub("model"))
    identity = r.attr("identity", "bool")
    K = r.attr("n_tasks", "int", lo=1)
    nT = model.T.size
    if identity and K != nT:
        raise r.fail(f"corrupted metadata (an identity basis of {K} tasks for {nT} terminal states)")
    return model, None if identity else r.array("Q_T", "f8", (nT, K)), K


def _decode_log_Z(r: _Reader, storage: str, shape: tuple[int, int]):
    """``log Z_N`` as stored: a dense array, or the CSR entries of a truncated basis."""
    if storage == "entries":
        indptr = r.array("log_Z_N.indptr", "int", (shape[0] + 1,))
        data = r.array("log_Z_N.data", "f8", (None,))
        indices = r.array("log_Z_N.indices", "int", (data.size,))
        E = SparseLogBasis(indptr.astype(np.int64), indices, data, shape)
        problem = E.check()
        if problem is not None:
            raise r.fail(f"corrupted (log_Z_N: {problem})")
        values = data
    elif storage == "dense":
        E = values = r.array("log_Z_N", "f8", shape)
    else:
        raise r.fail(f"corrupted metadata (unknown basis storage {storage!r})")
    if np.any(np.isnan(values) | (values == np.inf)):
        raise r.fail("corrupted (log_Z_N has NaN or +inf entries)")
    return E


def _decode_basis_fields(r: _Reader, model: LMDP, Q_T: np.ndarray | None, K: int) -> Basis:
    """A :class:`Basis` from the ``basis`` attrs of a format-2 file (``r`` reads them)."""
    log_Z = _decode_log_Z(r, r.attr("storage", "str"), (model.N.size, K))
    values = {name: r.attr(name, typ.rstrip("?"), nullable=typ.endswith("?"), lo=0 if typ[0] in "if" else None)
              for name, typ in _BASIS_FIELDS.items()}
    st = r.sub("strategy", arrays=False)
    kind = st.attr("kind", "str")
    if kind == "Exact":
        make = lambda: Exact(st.attr("method", "str"))  # noqa: E731
    elif kind == "Truncated":
        make = lambda: Truncated(margin=st.attr("margin", "float", nullable=True),  # noqa: E731
                                 radius=st.attr("radius", "int", lo=0, nullable=True))
    else:
        raise r.fail(f"corrupted metadata (unknown basis strategy {kind!r})")
    strategy = r.build("basis strategy", make)
    return r.build("Basis", lambda: Basis(model=model, log_Z_N=log_Z, Q_T=Q_T, strategy=strategy, **values))


def _decode_v1_basis(r: _Reader, model: LMDP, Q_T: np.ndarray | None, K: int) -> Basis | None:
    """The basis of a format-1 ``MultitaskLMDP`` file (attrs ``presolved``, ``truncated``,
    ``storage``, ``info``), or None when it was not presolved."""
    if not r.attr("presolved", "bool"):
        return None
    storage = r.attr("storage", "str") if "storage" in r.attrs else "dense"
    truncated = r.attr("truncated", "bool")
    if storage == "entries" and not truncated:
        raise r.fail("corrupted metadata (a basis stored by its entries is a truncated one)")
    log_Z = _decode_log_Z(r, storage, (model.N.size, K))
    info = r.sub("info", arrays=False)
    if info.attr("n_tasks", "int") != K:
        raise r.fail(f"corrupted metadata (presolve info counts {info.attrs['n_tasks']} tasks, the basis has {K})")
    described = info.attr("method", "str")
    method, _, where = described.partition(" on ")
    workers = where.split(" ")[0] if where.endswith(" Dask workers") else None
    if truncated:
        cut = method.removeprefix("stable (").removesuffix(")").split(" ")
        if len(cut) != 2 or cut[0] not in ("radius", "margin"):
            raise r.fail(f"corrupted metadata (a truncated basis of method {described!r})")
        make = lambda: Truncated(**{cut[0]: float(cut[1]) if cut[0] == "margin" else int(cut[1])})  # noqa: E731
        method = "stable"
    else:
        make = lambda: Exact("stable" if method == "stable" else "auto")  # noqa: E731
    try:
        strategy = make()
        workers = None if workers is None else int(workers)
    except ValueError as exc:
        raise r.fail(f"corrupted metadata (basis method {described!r}: {exc})") from exc
    converged = info.attr("converged", "bool")
    return r.build("Basis", lambda: Basis(
        model=model, log_Z_N=log_Z, Q_T=Q_T, strategy=strategy, method=method, tol=None, converged=converged,
        unconverged=0 if converged else None, sweeps=None, entries=info.attr("entries", "int", lo=0),
        seconds=info.attr("seconds", "float"), dask_workers=workers))


def _decode_multitask(r: _Reader) -> MultitaskLMDP:
    model, Q_T, K = _decode_tasks(r)
    if r.version == 1:
        basis = _decode_v1_basis(r, model, Q_T, K)
    else:
        basis = None if r.attrs.get("basis", "?") is None else _decode_basis_fields(r.sub("basis", arrays=False), model, Q_T, K)
    return r.build("MultitaskLMDP", lambda: MultitaskLMDP(model, Q_T) if basis is None else MultitaskLMDP(basis))


def _decode_basis(r: _Reader) -> Basis:
    model, Q_T, K = _decode_tasks(r)
    return _decode_basis_fields(r.sub("basis", arrays=False), model, Q_T, K)


_DECODERS = {"LMDP": _decode_lmdp, "MDP": _decode_mdp, "Solution": _decode_solution, "Basis": _decode_basis,
             "MultitaskLMDP": _decode_multitask}
