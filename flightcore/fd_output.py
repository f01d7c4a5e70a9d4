"""This process's stdout and stderr sent to a file at the file-descriptor level, for a stretch of code.

At the descriptor level so that what native code and child processes print goes there too (acados' generator,
make and gcc; the flights a sweep worker starts), not only Python's ``sys.stdout``.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = ["output_to"]


@contextlib.contextmanager
def output_to(path: Path, mode: str = "w") -> Iterator[None]:
    """Descriptors 1 and 2 into ``path`` (opened with ``mode``: "w" or "ab") until the block ends."""
    with open(path, mode) as out:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        os.dup2(out.fileno(), 1)
        os.dup2(out.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
