"""The ``lmdp`` command's entry point (also ``python -m lmdp``).

It imports nothing heavy before it has made Ctrl-C quiet: a SIGINT while numpy, scipy and
numba load (the first second or two) ends the command with one line and exit code 130, like
one that comes later (:func:`lmdp.cli.main` handles those).
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_while_loading(signum, frame):  # pragma: no cover - exercised in a subprocess
    try:
        sys.stderr.write("lmdp: interrupted\n")
        sys.stderr.flush()
    finally:
        os._exit(130)  # nothing is written yet: no cleanup to run


def main() -> int:
    """Run the ``lmdp`` command with ``sys.argv``; returns its exit code."""
    previous = signal.signal(signal.SIGINT, _interrupted_while_loading)
    from .cli import main as cli_main  # numpy, scipy, numba

    signal.signal(signal.SIGINT, previous)  # from here on Ctrl-C is a KeyboardInterrupt that main() catches
    return cli_main()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
