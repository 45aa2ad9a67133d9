"""Progress bars for the command line (tqdm): on stderr, only when it is a terminal."""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, Iterator

from ._callbacks import Progress


@contextlib.contextmanager
def progress_bar(desc: str, *, quiet: bool = False, unit: str = "it") -> Iterator[Callable[..., None]]:
    """Yield a callback that drives a tqdm bar on stderr: ``callback(progress)``.

    The callback takes an :class:`lmdp.Progress` (the library's callback protocol; its ``done``
    and ``total``, with ``detail`` shown after the bar), or ``(done, total)`` from code that
    still reports that way. It returns None: the computation is never asked to stop.

    The bar is silent with ``quiet`` and when stderr is not a terminal (logs, pipes, CI), so
    the callback is then a no-op. The bar is created on the first call, once the total is known.

    Parameters
    ----------
    desc : str
        Text before the bar.
    quiet : bool
        No bar at all.
    unit : str
        What is counted (``"episode"``, ``"run"``, ...).
    """
    if quiet or not sys.stderr.isatty():
        yield lambda progress, total=None: None
        return
    from tqdm import tqdm

    bar = None

    def update(progress: Progress | int, total: int | None = None) -> None:
        nonlocal bar
        detail = ""
        if isinstance(progress, Progress):
            done, total, detail = progress.done, progress.total, progress.detail
        else:
            done = int(progress)
        if bar is None or bar.total != total:
            if bar is not None:
                bar.close()
            bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True)
        bar.update(done - bar.n)
        if detail and detail != bar.postfix:
            bar.set_postfix_str(detail)  # drawn when it changes (a new method of the experiment)

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()
