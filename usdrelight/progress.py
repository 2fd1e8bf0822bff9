"""Progress of counted work: a bar on a terminal, plain log lines everywhere else.

This is the one place that decides how progress is shown. Stages report counted work through
:func:`start` (``StageContext.steps`` and ``StageContext.track``) and free text through their
logger; neither they nor the algorithms they call ask what the console is.

- stderr is a terminal (and ``TERM`` is not ``dumb``): a tqdm bar on stderr, removed when the
  work ends; log records sent meanwhile to a handler on that stream are printed above the bar.
- anything else (a farm log, a pipe, a file, a test): one INFO line per item through the logger;
  with more than :data:`PLAIN_LINES` items, every ceil(total / PLAIN_LINES)-th item and the last.
  Notes on an item are INFO lines, finer details (a render's passes) DEBUG lines.
- the logger does not emit INFO (``usdrelight -q``): nothing.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
from typing import IO, Iterator

#: Counted work with more items than this logs every ceil(total / PLAIN_LINES)-th item only.
PLAIN_LINES = 20  # display only
#: Characters of the bar itself; the description, count and times come before it, the current
#: item's label and notes after it, cut at the terminal's width.
BAR_WIDTH = 24  # display only


def is_terminal(stream: IO[str]) -> bool:
    """True when ``stream`` is an interactive terminal that can redraw a bar in place: it is a
    TTY, ``TERM`` is not ``dumb``, and the terminal does not report zero columns (a pseudo-terminal
    without a size, where tqdm would draw nothing)."""
    try:
        if not stream.isatty() or os.environ.get("TERM") == "dumb":
            return False
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
    try:
        return os.get_terminal_size(stream.fileno()).columns > 0
    except (AttributeError, ValueError, OSError):  # no file descriptor (a stream object in a test): trust isatty
        return True


class Steps:
    """``total`` items of work, started one at a time: ``step(label)`` as each item starts.

    Calling the object starts the next item and counts the one before it as done; :meth:`note`
    and :meth:`detail` report free text about the current item; :meth:`close` (or leaving a
    ``with`` block) ends the work. Made by :func:`start`, which picks the mode.
    """

    def __init__(self, total: int, description: str, logger: logging.Logger, prefix: str = "", *,
                 bar=None, quiet: bool = False):
        self.total = max(0, int(total))
        self.description = description
        self.started = 0  # items started so far; all but the last are done
        self.closed = False
        self._logger, self._prefix, self._bar, self._quiet = logger, prefix, bar, quiet
        self._every = max(1, math.ceil(self.total / PLAIN_LINES))
        self._label = ""
        self._on_close: list = []  # callables run once by close(), last added first

    def __call__(self, label: str = "") -> None:
        """Start the next item; ``label`` names it (a probe's path, a view, a lighting)."""
        self.started += 1
        self._label = label
        if self._bar is not None:
            self._bar.update(self.started - 1 - self._bar.n)
            self._bar.set_postfix_str(label)
        elif not self._quiet and ((self.started - 1) % self._every == 0 or self.started >= self.total):
            self._logger.info("%s%s %d/%d%s", self._prefix, self.description, self.started, self.total,
                              f" {label}" if label else "")

    def note(self, message: str) -> None:
        """Free text about the current item (an iteration's error): on the bar, or an INFO line."""
        if self._bar is not None:
            # the changing text first: a line longer than the terminal is cut at its end
            self._bar.set_postfix_str(f"{message} · {self._label}" if self._label else message)
        elif not self._quiet:
            self._logger.info("%s%s", self._prefix, message)

    def detail(self, message: str) -> None:
        """Finer progress of the current item (a render's passes): on the bar, else a DEBUG line."""
        if self._bar is not None:
            self.note(message)
        else:
            self._logger.debug("%s%s", self._prefix, message)

    def close(self) -> None:
        """End the work: a bar counts the started items as done and is removed. Idempotent."""
        if self.closed:
            return
        self.closed = True
        if self._bar is not None:
            self._bar.update(self.started - self._bar.n)
        while self._on_close:
            self._on_close.pop()()

    def on_close(self, callback) -> None:
        """Run ``callback()`` when the work is closed (callbacks added last run first)."""
        self._on_close.append(callback)

    def __enter__(self) -> "Steps":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class _AboveBarHandler(logging.Handler):
    """Stands in for a console handler while a bar is drawn: prints records with ``tqdm.write``
    (above the bar) through the original handler's level, filters and formatter."""

    def __init__(self, original: logging.Handler, stream: IO[str]):
        super().__init__(original.level)
        self.original, self.stream = original, stream
        self.filters = list(original.filters)

    def format(self, record: logging.LogRecord) -> str:
        return self.original.format(record)

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=self.stream)
        except Exception:  # a logging handler never raises into the code that logs
            self.handleError(record)


@contextlib.contextmanager
def _log_above_bar(logger: logging.Logger, stream: IO[str]) -> Iterator[None]:
    """Swap the handlers that write to ``stream`` on ``logger`` and the ancestors it propagates
    to for :class:`_AboveBarHandler` until the block ends."""
    swapped = []
    current: logging.Logger | None = logger
    while current is not None:
        originals = list(current.handlers)
        replaced = [_AboveBarHandler(h, stream) if isinstance(h, logging.StreamHandler) and h.stream is stream else h
                    for h in originals]
        if any(a is not b for a, b in zip(replaced, originals)):
            current.handlers = replaced
            swapped.append((current, originals))
        current = current.parent if current.propagate else None
    try:
        yield
    finally:
        for owner, originals in swapped:
            owner.handlers = originals


def start(total: int, description: str, *, logger: logging.Logger, prefix: str = "",
          stream: IO[str] | None = None) -> Steps:
    """Begin ``total`` items of counted work; use the result in a ``with`` block or :meth:`Steps.close` it.

    total : number of items (more calls than that only stretch the count)
    description : what the items are, plural ("probes", "renders", "rendered iterations")
    logger : where plain lines go, and whose INFO level decides whether anything is shown
    prefix : put before each plain line and the bar's description (a stage's "name: ")
    stream : the console (default: ``sys.stderr`` at the time of the call); a bar is drawn only
             when it is a terminal (:func:`is_terminal`)
    """
    stream = sys.stderr if stream is None else stream
    if not logger.isEnabledFor(logging.INFO):
        return Steps(total, description, logger, prefix, quiet=True)
    if not is_terminal(stream):
        return Steps(total, description, logger, prefix)
    from tqdm import tqdm

    bar = tqdm(total=max(0, int(total)), desc=f"{prefix}{description}", file=stream, leave=False, dynamic_ncols=True,
               bar_format="{desc} {n_fmt}/{total_fmt} |{bar:%d}| {elapsed}<{remaining}{postfix}" % BAR_WIDTH)
    redirect = _log_above_bar(logger, stream)
    redirect.__enter__()
    counter = Steps(total, description, logger, prefix, bar=bar)
    counter.on_close(bar.close)
    counter.on_close(lambda: redirect.__exit__(None, None, None))
    return counter
