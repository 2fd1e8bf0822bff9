"""One run per output folder: an exclusive lock file, ``OUTDIR/.usdrelight.lock``.

Two ``usdrelight process`` runs (or two farm jobs) on one OUTDIR would interleave their stage
layers, asset folders and the clean-up of each other's staging folders. :func:`exclusive_run`
holds the lock for the length of a run:

* the lock is created with ``O_CREAT | O_EXCL`` (atomic on local file systems and on NFS v3+), and
  holds the owner's host, process id, start time and command line (JSON);
* a lock whose process is gone (same host, the pid no longer exists) is stale: it is broken, with
  a warning naming the run it belonged to;
* a lock held by a live process, or by another host (whose processes cannot be checked from here),
  is an :class:`OutputLocked` error (exit 2) that says who holds it and how to proceed;
* the lock is removed when the run ends, however it ends -- only if it is still this run's.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Iterator

from usdrelight.errors import InputError

#: The lock file's name inside OUTDIR.
LOCK_NAME = ".usdrelight.lock"

logger = logging.getLogger("usdrelight")


class OutputLocked(InputError):
    """Another run holds the output folder's lock."""


def _owner() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv)}


def _process_exists(pid: int) -> bool:
    """Whether a process ``pid`` exists on this host (one of another user counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_lock(out_dir: str | os.PathLike) -> dict | None:
    """The lock's owner record ({host, pid, started, command}), None when there is no lock;
    an unreadable lock file (a run killed while writing it) reads as ``{}``."""
    path = Path(out_dir) / LOCK_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        record = json.loads(text)
    except json.JSONDecodeError:
        return {}
    return record if isinstance(record, dict) else {}


def _describe(record: dict) -> str:
    return (f"pid {record.get('pid', '?')} on {record.get('host', '?')}, started {record.get('started', '?')}"
            f" ({record.get('command', '?')})")


def _try_create(path: Path, record: dict) -> bool:
    try:
        handle = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
    except FileExistsError:
        return False
    with os.fdopen(handle, "w") as stream:
        json.dump(record, stream)
    return True


@contextlib.contextmanager
def exclusive_run(out_dir: str | os.PathLike) -> Iterator[dict]:
    """Hold ``out_dir``'s lock for the ``with`` block (the folder is created if needed).

    yields the lock's record; raises OutputLocked when another live run holds it (nothing is
    written then), InputError when the folder cannot be written.
    """
    folder = Path(out_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"cannot create the output folder ({err.strerror})", where=str(folder),
                         fix="choose another output folder (usdrelight process -o) or fix its permissions") from err
    path = folder / LOCK_NAME
    record = _owner()
    for _ in range(3):  # create; or break a stale lock and create again (another run may race us)
        try:
            if _try_create(path, record):
                break
        except OSError as err:
            raise InputError(f"cannot write the lock file ({err.strerror})", where=str(path),
                             fix="choose another output folder (usdrelight process -o) or fix its permissions") from err
        held = read_lock(folder)
        if held is None:
            continue  # released between our attempt and the read: try again
        same_host = held.get("host") == record["host"]
        pid = held.get("pid")
        if same_host and isinstance(pid, int) and not _process_exists(pid):
            logger.warning("%s: breaking a stale lock of a run that is gone (%s)", path, _describe(held))
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        if not held:  # unreadable: a run killed while writing it, or something else entirely
            raise OutputLocked("the output folder's lock file cannot be read", where=str(path),
                               fix="if no usdrelight run is writing this folder, delete the lock file and run again")
        if same_host:
            raise OutputLocked(f"another usdrelight run is writing this output folder ({_describe(held)})",
                               where=str(folder), fix="wait for it to finish, or use another output folder (usdrelight process -o)")
        raise OutputLocked(f"a usdrelight run on another machine holds this output folder ({_describe(held)}); "
                           "its process cannot be checked from here", where=str(folder),
                           fix=f"if that run is gone, delete {path} and run again; otherwise wait, or use another "
                               "output folder (usdrelight process -o)")
    else:
        raise OutputLocked("could not take the output folder's lock (other runs keep taking it)", where=str(path),
                           fix="run again once the other runs are done")
    try:
        yield record
    finally:
        if read_lock(folder) == record:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
