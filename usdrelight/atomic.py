"""Atomic file writes: write a temporary file in the destination folder, then ``os.replace``.

A reader (or a process killed mid-write) sees either the old file or the new one, never half of
one. The temporary file gets the permissions a normally created file would get (0666 & ~umask),
not mkstemp's private 0600, so results can be handed to other users and farm machines.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator

from usdrelight.errors import InputError


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_output_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    On error the temporary file is removed and ``path`` is left as it was. A missing or read-only
    folder gives an InputError naming the path.
    """
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    try:
        handle, temporary_path = tempfile.mkstemp(prefix=f".{name}.", suffix=os.path.splitext(name)[1] or ".tmp", dir=folder)
    except OSError as err:
        raise InputError(f"cannot write here ({err.strerror})", where=path, fix="create the folder or fix its permissions") from err
    os.close(handle)
    try:
        yield temporary_path
        os.chmod(temporary_path, _default_mode())
        os.replace(temporary_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(temporary_path)
        raise
