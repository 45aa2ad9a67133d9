"""lmdp._files: folders written as a whole, temporaries removed on SIGTERM and after SIGKILL, errors in the
user's terms."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import lmdp._files as files
from lmdp._files import atomic_folder, atomic_write_text, remove_stale

posix_only = pytest.mark.skipif(os.name != "posix", reason="POSIX signals and process ids")
SRC = str(Path(files.__file__).resolve().parents[1])


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder`` with its content (files), target (links) or None (folders)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        out[rel] = os.readlink(p) if p.is_symlink() else (p.read_bytes() if p.is_file() else None)
    return out


def old_results(tmp_path: Path, with_subfolder: bool = False) -> Path:
    out = tmp_path / "results"
    with atomic_folder(out) as tmp:
        for name in ("paper.md", "paper.json", "fig1.png", "fig2.png"):
            (tmp / name).write_text(f"old {name}")
    (out / "notes.txt").write_text("the user's own file")
    (out / "link").symlink_to("notes.txt")
    if with_subfolder:
        (out / "drafts").mkdir()
        (out / "drafts" / "d.txt").write_text("draft")
    return out


def temporaries(*folders: Path) -> list[str]:
    return [p.name for f in folders if f.is_dir() for p in f.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------------------- atomic_folder
def test_a_new_folder_appears_whole(tmp_path):
    out = tmp_path / "a" / "b" / "results"
    with atomic_folder(out) as tmp:
        assert tmp.parent == out.parent and tmp.name.startswith(".results.") and not out.exists()
        (tmp / "x.txt").write_text("x")
        atomic_write_text(tmp / "y.txt", "y")
    assert snapshot(out) == {"x.txt": b"x", "y.txt": b"y"}
    assert temporaries(out.parent, out) == []
    mask = os.umask(0)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~mask


@pytest.mark.parametrize("with_subfolder", [False, True], ids=["exchanged", "in-place"])
@pytest.mark.parametrize("exc", [KeyboardInterrupt(), OSError(errno.ENOSPC, "No space left on device")])
def test_an_interrupted_write_leaves_the_old_folder_as_it_was(tmp_path, exc, with_subfolder):
    out = old_results(tmp_path, with_subfolder)
    before = snapshot(out)
    with pytest.raises(type(exc)):
        with atomic_folder(out) as tmp:
            (tmp / "paper.md").write_text("new paper.md")
            atomic_write_text(tmp / "paper.json", "new paper.json")
            raise exc
    assert snapshot(out) == before
    assert temporaries(tmp_path) == [] and ".results" not in " ".join(temporaries(out))


def test_an_interrupted_first_run_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "deeper" / "results"
    with pytest.raises(KeyboardInterrupt):
        with atomic_folder(out) as tmp:
            (tmp / "paper.md").write_text("half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []  # neither results nor the folders made for it


@pytest.mark.parametrize("with_subfolder", [False, True], ids=["exchanged", "in-place"])
def test_a_complete_write_replaces_its_files_and_keeps_the_others(tmp_path, with_subfolder):
    out = old_results(tmp_path, with_subfolder)
    with atomic_folder(out) as tmp:
        for name in ("paper.md", "paper.json", "fig1.png"):
            (tmp / name).write_text(f"new {name}")
    after = snapshot(out)
    assert after.pop("paper.md") == b"new paper.md" and after.pop("fig1.png") == b"new fig1.png"
    assert after.pop("paper.json") == b"new paper.json"
    assert after.pop("fig2.png") == b"old fig2.png"  # not written this time: kept
    assert after.pop("notes.txt") == b"the user's own file" and after.pop("link") == "notes.txt"
    assert after == ({"drafts": None, "drafts/d.txt": b"draft"} if with_subfolder else {})
    assert temporaries(tmp_path) == [] and temporaries(out) == []


def test_without_renameat2_the_folders_are_swapped_by_two_renames(tmp_path, monkeypatch):
    out = old_results(tmp_path)
    monkeypatch.setattr(files, "_rename_exchange", lambda a, b: False)
    with atomic_folder(out) as tmp:
        (tmp / "paper.md").write_text("new")
    assert (out / "paper.md").read_text() == "new" and (out / "notes.txt").exists()
    assert temporaries(tmp_path) == []


def test_the_current_folder_is_updated_in_place(tmp_path, monkeypatch):
    out = old_results(tmp_path)
    monkeypatch.chdir(out)
    inode = out.stat().st_ino
    with atomic_folder(".") as tmp:
        assert tmp.parent == out  # staged inside: the process's own folder is never swapped away
        (tmp / "paper.md").write_text("new")
    assert out.stat().st_ino == inode and Path("paper.md").read_text() == "new" and Path("notes.txt").exists()
    assert temporaries(out) == []


def test_a_failed_move_in_place_puts_every_entry_back(tmp_path, monkeypatch):
    out = old_results(tmp_path, with_subfolder=True)  # a subfolder of its own: updated in place
    before = snapshot(out)
    real = os.replace
    moved = []

    def fail_on_the_third(src, dst):
        if Path(dst).parent == out:
            moved.append(dst)
            if len(moved) == 3:
                raise OSError(errno.EIO, "Input/output error", str(dst))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", fail_on_the_third)
    with pytest.raises(OSError, match="Input/output"):
        with atomic_folder(out) as tmp:
            for name in ("fig1.png", "fig2.png", "new.png", "paper.md"):
                (tmp / name).write_text("new")
    monkeypatch.undo()
    assert snapshot(out) == before and temporaries(out) == [] and temporaries(tmp_path) == []


def test_a_file_in_place_of_the_folder_is_refused_before_writing(tmp_path):
    (tmp_path / "results").write_text("x")
    with pytest.raises(NotADirectoryError, match="results"):
        with atomic_folder(tmp_path / "results"):
            pytest.fail("the block must not run")


# ---------------------------------------------------------------------------- SIGTERM
WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {src!r})
    from lmdp._files import atomic_folder, atomic_write_binary

    target, ready = Path(sys.argv[1]), Path(sys.argv[2])

    def slow(f):
        f.write(b"x" * 100_000)
        f.flush()
        ready.write_text("writing")
        time.sleep(30)

    if sys.argv[3] == "file":
        atomic_write_binary(target, slow)
    else:
        with atomic_folder(target) as tmp:
            (tmp / "a.txt").write_text("new")
            atomic_write_binary(tmp / "b.bin", slow)
""")


@pytest.mark.slow
@posix_only
@pytest.mark.parametrize("what", ["file", "folder"])
def test_sigterm_during_a_slow_write_leaves_no_temporary(tmp_path, what):
    work = tmp_path / "work"
    work.mkdir()
    target = work / ("basis.npz" if what == "file" else "results")
    if what == "file":
        target.write_bytes(b"old")
    else:
        target.mkdir()
        (target / "a.txt").write_text("old")
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(src=SRC))
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, str(script), str(target), str(ready), what])
    try:
        deadline = time.monotonic() + 20
        while not ready.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the writer did not start"
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == -signal.SIGTERM  # still ends by SIGTERM (143 in a shell)
    finally:
        proc.kill()
        proc.wait()
    assert sorted(p.name for p in work.iterdir()) == [target.name]  # no .basis.npz.*.tmp, no .results.*
    if what == "file":
        assert target.read_bytes() == b"old"
    else:
        assert snapshot(target) == {"a.txt": b"old"}


@posix_only
def test_a_program_that_handles_sigterm_keeps_its_handler(tmp_path):
    seen = []

    def handler(signum, frame):
        seen.append(signum)

    def write(f):
        assert signal.getsignal(signal.SIGTERM) is handler
        os.kill(os.getpid(), signal.SIGTERM)
        f.write(b"done")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        files.atomic_write_binary(tmp_path / "x", write)
        assert signal.getsignal(signal.SIGTERM) is handler
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert seen == [signal.SIGTERM] and (tmp_path / "x").read_bytes() == b"done"


@posix_only
def test_the_default_sigterm_action_is_restored_after_a_write(tmp_path):
    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        atomic_write_text(tmp_path / "x", "x")
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, previous)


# ---------------------------------------------------------------------------- stale temporaries
def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def temp(folder: Path, name: str, pid: int, *, age: float = 3600.0, folder_kind: bool = False) -> Path:
    p = folder / f".{name}.{pid}.ab3d_f9z.tmp"
    if folder_kind:
        p.mkdir()
        (p / "inside").write_text("x")
    else:
        p.write_bytes(b"half a basis")
    t = time.time() - age
    os.utime(p, (t, t))
    return p


@posix_only
def test_a_stale_temporary_of_a_dead_writer_is_removed_by_the_next_save(tmp_path):
    import lmdp
    from lmdp.domains import GridWorld

    gone = temp(tmp_path, "basis.npz", dead_pid())
    alive = temp(tmp_path, "basis.npz", os.getppid())  # a writer that still runs
    fresh = temp(tmp_path, "basis.npz", dead_pid(), age=0.0)  # a writer in another PID namespace, perhaps
    other = temp(tmp_path, "other.npz", dead_pid())  # another target's: not this save's business
    mine = tmp_path / ".basis.npz.12345.tmp"  # not our naming
    mine.write_text("a user's file")
    lmdp.save(tmp_path / "basis.npz", GridWorld.named("tiny").to_lmdp())
    assert not gone.exists()
    assert alive.exists() and fresh.exists() and other.exists() and mine.exists()


@posix_only
def test_a_stale_temporary_folder_is_removed_by_the_next_folder_write(tmp_path):
    gone = temp(tmp_path, "results", dead_pid(), folder_kind=True)
    alive = temp(tmp_path, "results", os.getpid(), folder_kind=True)
    with atomic_folder(tmp_path / "results") as tmp:
        (tmp / "a").write_text("a")
    assert not gone.exists() and alive.exists()
    assert remove_stale(tmp_path, "results") == []


# ---------------------------------------------------------------------------- errors in the user's terms
def test_a_failed_rename_names_the_target_not_the_temporary(tmp_path, monkeypatch):
    def refuse(src, dst):
        raise OSError(errno.EXDEV, "Invalid cross-device link", src, dst)

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError) as info:
        atomic_write_text(tmp_path / "out.txt", "x")
    monkeypatch.undo()
    assert str(info.value) == f"[Errno {errno.EXDEV}] Invalid cross-device link: '{tmp_path / 'out.txt'}'"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not os.path.isdir("/sys") or os.name != "posix", reason="Linux /sys")
def test_an_unwritable_place_is_named_as_given(tmp_path):
    with pytest.raises(OSError) as info:
        atomic_write_text("/sys/x.npz", "x")
    assert "/sys" in str(info.value) and ".tmp" not in str(info.value) and ".x.npz" not in str(info.value)
    with pytest.raises(OSError) as info:
        files.check_destination("/sys/x.npz")
    assert "/sys" in str(info.value) and ".tmp" not in str(info.value)
