"""Progress of counted work: plain log lines off a terminal, a tqdm bar on one (a real pty)."""

from __future__ import annotations

import io
import logging
import os

import pytest

from usdrelight import progress
from usdrelight.stages.context import StageContext


class _Lines(logging.Handler):
    """Keeps every record's level and message."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[tuple[int, str]] = []

    def emit(self, record):
        self.records.append((record.levelno, record.getMessage()))

    def at(self, level):
        return [message for levelno, message in self.records if levelno == level]


@pytest.fixture
def logger():
    log = logging.getLogger("usdrelight.test_progress")
    lines = _Lines()
    log.handlers[:] = [lines]
    log.setLevel(logging.DEBUG)
    log.propagate = False
    log.lines = lines
    yield log
    log.handlers[:] = []


def test_off_a_terminal_each_item_is_one_plain_line_and_details_are_debug(logger):
    stream = io.StringIO()
    with progress.start(3, "probes", logger=logger, prefix="calibrate: ", stream=stream) as step:
        step("/Probe/a")
        step.note("measuring the reflectance")
        step.detail("pass 1/4 (16/64 spp)")
        step("/Probe/b")
        step("/Probe/c")
    assert logger.lines.at(logging.INFO) == ["calibrate: probes 1/3 /Probe/a", "calibrate: measuring the reflectance",
                                             "calibrate: probes 2/3 /Probe/b", "calibrate: probes 3/3 /Probe/c"]
    assert logger.lines.at(logging.DEBUG) == ["calibrate: pass 1/4 (16/64 spp)"]
    assert stream.getvalue() == ""  # no bar, no control characters in a log file


def test_long_work_logs_every_nth_item_and_the_last(logger):
    total = 3 * progress.PLAIN_LINES + 5
    with progress.start(total, "renders", logger=logger, stream=io.StringIO()) as step:
        for index in range(total):
            step(f"r{index}")
    lines = logger.lines.at(logging.INFO)
    assert lines[0] == f"renders 1/{total} r0" and lines[-1] == f"renders {total}/{total} r{total - 1}"
    assert len(lines) <= progress.PLAIN_LINES + 1


def test_nothing_is_shown_when_the_logger_is_quiet(logger):
    logger.setLevel(logging.WARNING)
    with progress.start(2, "probes", logger=logger, stream=io.StringIO()) as step:
        step("a")
        step.note("b")
    assert logger.lines.records == []


def test_on_a_terminal_a_bar_is_drawn_and_log_lines_go_above_it(logger):
    import fcntl
    import struct
    import termios

    controller, terminal = os.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    stream = os.fdopen(terminal, "w")
    console = logging.StreamHandler(stream)
    logger.handlers[:] = [console]
    try:
        assert progress.is_terminal(stream)
        with progress.start(3, "probes", logger=logger, prefix="calibrate: ", stream=stream) as step:
            step("/Probe/a")
            logger.warning("a warning while the bar is drawn")
            step.detail("pass 2/4")
            step("/Probe/b")
        assert logger.handlers == [console]  # the console handler is back
        stream.flush()
        os.set_blocking(controller, False)
        written = os.read(controller, 1 << 16).decode()
    finally:
        stream.close()
        os.close(controller)
    assert "calibrate: probes 0/3" in written and "pass 2/4 · /Probe/a" in written and "probes 1/3" in written
    # the bar is cleared, the record printed on its own line, the bar redrawn below it
    before, record, after = written.partition("\ra warning while the bar is drawn\r\n")
    assert record and "probes 0/3" in before and "probes 0/3" in after


def _context(logger) -> StageContext:
    return StageContext(name="calibrate", stage=None, capture=None, layer=None, layer_path=None, asset_dir=None,
                        staging_dir=None, parameters={}, logger=logger)


def test_stage_context_notes_go_to_the_current_item_and_track_closes_on_break(logger):
    context = _context(logger)
    for probe in context.track(["/a", "/b", "/c"], "probes", label=str.upper):
        context.progress(f"working on {probe}")
        if probe == "/b":
            break
    assert logger.lines.at(logging.INFO) == ["calibrate: probes 1/3 /A", "calibrate: working on /a",
                                             "calibrate: probes 2/3 /B", "calibrate: working on /b"]
    assert context._counted == []  # left by break: closed


def test_closing_outer_work_closes_the_work_inside_it(logger):
    context = _context(logger)
    outer = context.steps(2, "lightings")
    inner = context.steps(4, "views")
    outer.close()
    assert inner.closed and context._counted == []
    left_open = context.steps(1, "probes")
    context.close_progress()
    assert left_open.closed
