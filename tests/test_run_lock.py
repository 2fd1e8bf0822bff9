"""One run per output folder (usdrelight/run_lock.py): a live run's lock stops a second run before
it writes anything, a dead run's lock is broken with a warning, another machine's lock says how to
break it, and the lock goes when the run ends, however it ends."""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import sys

import pytest

from usdrelight import cli
from usdrelight.pipeline import process
from usdrelight.run_lock import LOCK_NAME, OutputLocked, exclusive_run, read_lock


def _write_lock(folder, **record):
    folder.mkdir(parents=True, exist_ok=True)
    base = {"host": socket.gethostname(), "pid": 1, "started": "2026-12-22T10:00:00+0000", "command": "usdrelight process"}
    (folder / LOCK_NAME).write_text(json.dumps(base | record))


@pytest.fixture
def live_process():
    """A process that exists for the test's length (its pid holds the lock)."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield child.pid
    child.kill()
    child.wait()


def test_a_live_runs_lock_stops_a_second_run_before_it_writes_anything(sample_copy, tmp_path, live_process, capsys):
    out = tmp_path / "out"
    _write_lock(out, pid=live_process)
    with pytest.raises(OutputLocked) as raised:
        process(sample_copy, out, stages=["calibrate"])
    assert f"pid {live_process}" in str(raised.value) and "another usdrelight run" in str(raised.value)
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written, the lock untouched
    assert read_lock(out)["pid"] == live_process
    # the console tool: exit 2 (the user's situation, not a bug), the message on stderr
    assert cli.main(["process", str(sample_copy), "-o", str(out), "--stages", "calibrate"]) == 2
    assert "another usdrelight run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


def test_a_dead_runs_lock_is_broken_with_a_warning_and_the_run_goes_on(tmp_path, caplog):
    finished = subprocess.Popen([sys.executable, "-c", "pass"])
    finished.wait()  # its pid no longer exists (pids are not reused this fast)
    out = tmp_path / "out"
    _write_lock(out, pid=finished.pid)
    with caplog.at_level(logging.WARNING, logger="usdrelight"):
        with exclusive_run(out) as record:
            assert read_lock(out) == record and record["pid"] != finished.pid
    assert any("stale lock" in r.getMessage() and f"pid {finished.pid}" in r.getMessage() for r in caplog.records)
    assert not (out / LOCK_NAME).exists()


def test_another_machines_lock_is_an_error_that_says_how_to_break_it(tmp_path):
    out = tmp_path / "out"
    _write_lock(out, host="render-node-17.example", pid=4242)
    with pytest.raises(OutputLocked) as raised:
        with exclusive_run(out):
            pass
    text = str(raised.value)
    assert "render-node-17.example" in text and "another machine" in text and f"delete {out / LOCK_NAME}" in text
    assert read_lock(out)["host"] == "render-node-17.example"  # left for its owner


def test_the_lock_goes_when_the_run_fails_and_a_second_run_can_take_it(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with exclusive_run(out):
            assert (out / LOCK_NAME).exists()
            raise RuntimeError("a stage failed")
    assert not (out / LOCK_NAME).exists()
    with exclusive_run(out):
        with pytest.raises(OutputLocked):  # the same process again (a nested run) is refused too
            with exclusive_run(out):
                pass
        assert (out / LOCK_NAME).exists()
    assert not (out / LOCK_NAME).exists()


def test_an_unreadable_lock_is_not_broken_silently(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text("{trunc")
    with pytest.raises(OutputLocked, match="cannot be read"):
        with exclusive_run(out):
            pass
