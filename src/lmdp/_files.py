"""Atomic file and folder writes: a crash or an interrupt leaves the previous file (or folder) intact.

Every write goes to a temporary in the target's folder, named ``.{name}.{pid}.{random}.tmp``
(``name`` the target's name, ``pid`` the writer's process id), and is renamed over the
target when complete. An exception or ``KeyboardInterrupt`` removes the temporary; so does
SIGTERM, which a write turns into an exception while it runs (see :func:`_terminate_raises`)
before the process still ends by SIGTERM. What no handler can catch (SIGKILL, a power cut)
leaves the temporary behind: the next write to the same target removes the temporaries of
its name whose writer has ended (its process id is no longer alive and the temporary has not
changed for :data:`STALE_AFTER_S` seconds), never those of a writer that still runs.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
import time
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

#: A temporary whose writer's process is gone is removed once it is this old (seconds): a
#: writer in another PID namespace sharing the folder (a container) keeps its file fresh.
STALE_AFTER_S = 30.0

#: The random part of a temporary's name, as :mod:`tempfile` makes it.
_RANDOM = re.compile(r"[a-z0-9_]{8}")


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    return _atomic(path, lambda f: f.write(text.encode("utf-8")))


def atomic_savefig(fig, path, **kwargs) -> Path:
    """``fig.savefig`` to a temporary file, then rename it over ``path``."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return _atomic(path, lambda f: fig.savefig(f, format=fmt, **kwargs))


def atomic_write_binary(path, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(f)`` on a binary temporary file next to ``path``, fsync it, rename it over ``path``."""
    return _atomic(path, write)


def check_destination(path, *, probe: bool = True) -> Path:
    """Refuse, before any work, a destination that cannot be written.

    Parameters
    ----------
    path : str or os.PathLike
        The file to be written. Missing folders are fine (they are created on writing).
    probe : bool, optional
        Also create and remove a temporary file in the nearest existing folder, which finds
        what permissions alone do not tell (a read-only or pseudo file system such as
        ``/sys``, where even root cannot create files).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    IsADirectoryError
        When ``path`` is a folder.
    NotADirectoryError
        When a file stands where one of its folders should be.
    PermissionError, OSError
        When the nearest existing folder cannot be written; the error names ``path``.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "the output is a folder, not a file", str(path))
    _check_parents(path, probe)
    return path


def check_folder_destination(path, *, probe: bool = True) -> Path:
    """Refuse, before any work, an output folder that cannot be written (see :func:`atomic_folder`).

    A missing folder is fine; a file in its place, or a file where one of its parents should
    be, raises :class:`NotADirectoryError`; a parent that cannot be written raises
    :class:`PermissionError` (or the :class:`OSError` the probe met) naming ``path``.
    """
    path = Path(path)
    if str(path) in ("", "."):
        path = Path(os.getcwd())
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "the output folder is a file", str(path))
    _check_parents(path / "x" if path.is_dir() else path, probe, shown=path)
    return path


def _check_parents(path: Path, probe: bool, shown: Path | None = None) -> None:
    shown = path if shown is None else shown
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "a file stands where a folder of the output should be",
                                         str(parent))
            if not os.access(parent, os.W_OK | os.X_OK):
                raise PermissionError(errno.EACCES, "cannot write into this folder", str(parent))
            if probe:
                try:
                    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=parent)
                except OSError as exc:
                    raise _renamed(exc, shown) from exc
                os.close(fd)
                os.unlink(tmp)
            break


# ---------------------------------------------------------------------------- one file
def _atomic(path, write) -> Path:
    given = Path(path)
    path = check_destination(Path(os.path.realpath(path)), probe=False)  # through a symlink: replace its target
    with _terminate_raises():
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            remove_stale(path.parent, path.name)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, _mode_for(path))  # mkstemp makes the file 0600; keep what a plain open() would give
            os.replace(tmp, path)
        except BaseException as exc:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
            if isinstance(exc, OSError) and _is_ours(exc, path):
                raise _renamed(exc, given) from exc
            raise
    _fsync_dir(path.parent)
    return path


def _is_ours(exc: OSError, path: Path) -> bool:
    """Whether ``exc`` names one of our temporaries for ``path`` (or no file at all), not another file."""
    if exc.errno is None:
        return False
    names = [n for n in (exc.filename, exc.filename2) if n is not None]
    return not names or any(_temp_pid(Path(os.fsdecode(n)), path.name) is not None for n in names if
                            Path(os.fsdecode(n)).parent == path.parent)


def _renamed(exc: OSError, path: Path) -> OSError:
    """The same error (same class, by its errno) naming the user's ``path`` instead of a temporary."""
    return OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path))


def _temp_pid(p: Path, name: str) -> int | None:
    """The writer's process id when ``p`` is named as our temporaries for ``name``, else None."""
    prefix = f".{name}."
    if not (p.name.startswith(prefix) and p.name.endswith(".tmp")):
        return None
    pid, dot, rand = p.name[len(prefix):-len(".tmp")].partition(".")
    if not (dot and pid.isdigit() and _RANDOM.fullmatch(rand)):
        return None
    return int(pid)


def remove_stale(folder, name: str) -> list[Path]:
    """Remove the temporaries for ``name`` in ``folder`` that a writer killed outright left behind.

    Only files and folders named as this module names them (``.{name}.{pid}.{random}.tmp``)
    are considered, and only those whose process ``pid`` no longer runs and that have not
    changed for :data:`STALE_AFTER_S` seconds; those of running writers are kept. Errors are
    ignored (a temporary another process removes at the same time, a folder that cannot be
    read). On systems without POSIX process ids nothing is removed.

    Returns
    -------
    list of Path
        What was removed.
    """
    removed: list[Path] = []
    if os.name != "posix":
        return removed
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        pid = _temp_pid(Path(e.path), name)
        if pid is None or pid == os.getpid() or _alive(pid):
            continue
        try:
            if now - e.stat(follow_symlinks=False).st_mtime < STALE_AFTER_S:
                continue
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path)
            else:
                os.unlink(e.path)
        except OSError:
            continue
        removed.append(Path(e.path))
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: another user's process, alive
        return True
    return True


class Terminated(BaseException):
    """SIGTERM arrived during an atomic write: raised so that the write removes its temporaries.

    A BaseException, like KeyboardInterrupt, so that ``except Exception`` does not swallow it.
    The process then ends by SIGTERM all the same (exit status 143 in a shell).
    """


@contextlib.contextmanager
def _terminate_raises() -> Iterator[None]:
    """While the block runs, SIGTERM raises :class:`Terminated` (unwinding through its cleanups).

    Installed only in the main thread, and only where SIGTERM has its default action (a
    program that ignores SIGTERM or handles it itself keeps its own handler). After the block
    the default action is restored; when SIGTERM came, it is sent again, so that the process
    ends as SIGTERM ends it. A second SIGTERM during the cleanup is not raised again.
    """
    if os.name != "posix" or threading.current_thread() is not threading.main_thread() \
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    fired: list[int] = []

    def on_term(signum, frame):
        if not fired:
            fired.append(signum)
            raise Terminated(f"terminated by signal {signum}")

    signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    except Terminated:
        pass
    finally:
        if signal.getsignal(signal.SIGTERM) is on_term:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if fired:
            os.kill(os.getpid(), signal.SIGTERM)  # the default action now: the process ends here
            raise SystemExit(128 + signal.SIGTERM)  # pragma: no cover - not reached


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold back SIGINT and SIGTERM for the block, then deliver them (once each, in order).

    In the main thread the Python-level handlers are replaced by one that only records the
    signal: the OS may hand a signal to any thread of the process (numpy starts some), but
    Python runs its handlers in the main thread, so masking the calling thread alone is not
    enough. After the block the previous handlers come back and the recorded signals are
    raised again. Elsewhere (a worker thread) the calling thread's signal mask is used.
    """
    if threading.current_thread() is not threading.main_thread():
        if not hasattr(signal, "pthread_sigmask"):
            yield
            return
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        return
    pending: list[int] = []

    def defer(signum, frame):  # pragma: no cover - runs when a signal arrives in the block
        pending.append(signum)

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, defer)
        except (ValueError, OSError):  # pragma: no cover - a handler that cannot be set
            pass
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(pending):
            signal.raise_signal(sig)


# ---------------------------------------------------------------------------- a folder of files
@contextlib.contextmanager
def atomic_folder(out) -> Iterator[Path]:
    """Write a set of files into the folder ``out`` as a whole: all of them, or none.

    Yields a temporary folder ``.{name}.{pid}.{random}.tmp`` beside ``out``; the block writes
    its files there. When the block ends without an exception, the result replaces ``out``:

    - a missing ``out`` is the temporary folder renamed (its parents are created; when the
      block fails, the parents it created and that are still empty are removed again);
    - an existing ``out`` keeps what the block does not write: its other files and links are
      hard-linked (copied where links are not possible) into the temporary folder, which is
      then exchanged with ``out`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``; elsewhere
      two renames with SIGINT and SIGTERM held back), and the old folder is removed;
    - an existing ``out`` that cannot be exchanged (it is or holds the current folder, is a
      mount point, belongs to another user, its parent cannot be written, or it holds folders
      or special files the block does not replace) is updated in place: the written entries
      are moved into it one by one with SIGINT and SIGTERM held back, each replaced entry kept
      until all are in (and put back if a move fails). An interrupt cannot split that set; a
      power cut or SIGKILL during those few renames could.

    An exception, ``KeyboardInterrupt`` or SIGTERM (see :func:`_terminate_raises`) in the
    block removes the temporary folder and leaves ``out`` as it was. ``out`` given as a
    symlink to a folder: the folder it points to is replaced, the link kept.

    Parameters
    ----------
    out : str or os.PathLike
        The output folder.

    Yields
    ------
    pathlib.Path
        The temporary folder to write into (not ``out``: paths to the final files are
        ``out / name``).

    Examples
    --------
    >>> import pathlib, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     out = pathlib.Path(d) / "results"
    ...     with atomic_folder(out) as tmp:
    ...         _ = (tmp / "a.txt").write_text("a")
    ...         _ = (tmp / "b.txt").write_text("b")
    ...     sorted(p.name for p in out.iterdir())
    ['a.txt', 'b.txt']
    """
    given = Path(out)
    out = check_folder_destination(Path(os.path.realpath(given)), probe=False)
    parent = out.parent
    with _terminate_raises():
        created: list[Path] = []
        stage = None
        try:
            created = _make_folders(parent)
            remove_stale(parent, out.name)
            in_place = out.is_dir() and not _exchangeable(out)
            if out.is_dir():
                remove_stale(out, out.name)
            try:
                stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".tmp",
                                              dir=out if in_place else parent))
            except OSError as exc:
                raise _renamed(exc, given) from exc
            yield stage
            if in_place:
                _move_in(stage, out)
            elif not out.is_dir():
                os.chmod(stage, 0o777 & ~_umask())
                os.rename(stage, out)
                stage = None
            elif not _link_others(out, stage):
                _move_in(stage, out)
            else:
                _swap(stage, out)
        except BaseException:
            if stage is not None:
                shutil.rmtree(stage, ignore_errors=True)
            for folder in reversed(created):
                with contextlib.suppress(OSError):
                    folder.rmdir()
            raise
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)  # the old folder after a swap; the empty stage otherwise
        _fsync_dir(parent)


def _make_folders(folder: Path) -> list[Path]:
    """``mkdir -p folder``; the folders it created, outermost first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        if folder.parent == folder:
            break
        folder = folder.parent
    created = []
    for f in reversed(missing):
        try:
            f.mkdir()
        except FileExistsError:
            continue
        created.append(f)
    return created


def _exchangeable(out: Path) -> bool:
    """Whether ``out`` may be replaced by another folder (checked before writing)."""
    parent = out.parent
    if parent == out:
        return False
    cwd = Path(os.path.realpath(os.getcwd()))
    if cwd == out or out in cwd.parents:
        return False  # the current folder (of this process at least) would be left removed
    try:
        st, pst = os.stat(out), os.stat(parent)
    except OSError:
        return False
    if st.st_dev != pst.st_dev:  # a mount point
        return False
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        return False
    return os.access(parent, os.W_OK | os.X_OK) and os.access(out, os.W_OK | os.X_OK)


def _link_others(out: Path, stage: Path) -> bool:
    """Hard-link (or copy) into ``stage`` the files and links of ``out`` that the stage does not have.

    Returns False (linking nothing) when ``out`` holds a folder or a special file the stage
    does not replace, or when the stage cannot take the folder's owner: ``out`` is then
    updated in place instead.
    """
    st = os.stat(out)
    if os.stat(stage).st_gid != st.st_gid:
        try:
            os.chown(stage, -1, st.st_gid)
        except (OSError, AttributeError):
            return False
    others = [e for e in os.scandir(out) if not os.path.lexists(stage / e.name)]
    if any(not (e.is_symlink() or e.is_file(follow_symlinks=False)) for e in others):
        return False
    for e in others:
        if e.is_symlink():
            os.symlink(os.readlink(e.path), stage / e.name)
            continue
        try:
            os.link(e.path, stage / e.name, follow_symlinks=False)
        except OSError:
            shutil.copy2(e.path, stage / e.name, follow_symlinks=False)
    os.chmod(stage, stat.S_IMODE(st.st_mode))
    return True


def _swap(stage: Path, out: Path) -> None:
    """Exchange the folders ``stage`` and ``out`` (``stage`` then holds the old folder)."""
    if _rename_exchange(stage, out):
        _rescue(stage, out)
        return
    with _signals_held():
        os.rename(out, stage.with_name(stage.name + ".old"))
        try:
            os.rename(stage, out)
        except BaseException:
            os.rename(stage.with_name(stage.name + ".old"), out)
            raise
        os.rename(stage.with_name(stage.name + ".old"), stage)
    _rescue(stage, out)


def _rescue(old: Path, out: Path) -> None:
    """Move into ``out`` what appeared in the old folder while the new one was written (a race)."""
    for e in os.scandir(old):
        if not os.path.lexists(out / e.name):
            with contextlib.suppress(OSError):
                os.rename(e.path, out / e.name)


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _rename_exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step with Linux ``renameat2``; False where it is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    renameat2.restype = ctypes.c_int
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False  # not this kernel or file system: the two renames
    raise OSError(err, os.strerror(err), str(b))


def _move_in(stage: Path, out: Path) -> None:
    """Move every entry of ``stage`` into ``out``, all or none as far as SIGINT and SIGTERM go.

    Each entry of ``out`` that is replaced is kept (hard-linked, or renamed aside for a
    folder) in a second temporary folder until every move is done; when a move fails, the
    moves done so far are undone.
    """
    keep = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".tmp", dir=out))
    done: list[tuple[str, str]] = []  # (name, how the old entry was kept: "", "link" or "aside")
    try:
        with _signals_held():
            try:
                for name in sorted(os.listdir(stage)):
                    src, dst, old = stage / name, out / name, keep / name
                    how = ""
                    if os.path.lexists(dst):
                        how = "link"
                        if _is_folder(dst) or _is_folder(src):  # os.replace cannot put one over the other
                            how = "aside"
                        else:
                            try:
                                os.link(dst, old, follow_symlinks=False)
                            except OSError:
                                how = "aside"
                        if how == "aside":
                            os.rename(dst, old)
                    try:
                        os.replace(src, dst)
                    except BaseException:
                        if how == "aside":
                            os.rename(old, dst)
                        elif how == "link":
                            os.unlink(old)
                        raise
                    done.append((name, how))
            except BaseException:
                for name, how in reversed(done):
                    dst, old = out / name, keep / name
                    with contextlib.suppress(OSError):
                        if how == "":
                            os.rename(dst, stage / name)
                        elif how == "link":
                            os.replace(old, dst)
                        else:
                            os.rename(dst, stage / name)
                            os.rename(old, dst)
                raise
    finally:
        shutil.rmtree(keep, ignore_errors=True)
    _fsync_dir(out)


# ---------------------------------------------------------------------------- helpers
def _is_folder(p: Path) -> bool:
    return p.is_dir() and not p.is_symlink()


def _mode_for(path: Path) -> int:
    """The replaced file's permissions, or ``0o666`` less the umask for a new file."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (briefly visible to other threads)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
