"""Atomic file writes: a crash at any moment leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write to a temporary file beside `path`, fsync, then rename over `path`.

    The temporary file's name is drawn before the file is made, so that an exception at any moment removes it:
    also a KeyboardInterrupt, which can come between any two bytecodes, even inside tempfile.mkstemp after it
    made the file and before it said which (a Ctrl-C once left a .iterations.jsonl.*.tmp behind that way).
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise OSError(f"directory {path.parent} does not exist")
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o600)
        except FileExistsError:  # another writer's: not ours to remove
            continue
        except BaseException:
            tmp.unlink(missing_ok=True)  # made, if the exception came just after os.open
            raise
        break
    else:
        raise FileExistsError(f"no free temporary file name beside {path}")
    try:
        os.fchmod(fd, 0o644)  # records are meant to be read by others (as open() would make them)
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
