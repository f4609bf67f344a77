"""What reaches the console during a run (issue 19: a fresh ``make scene NAME=demo`` prints <= 80 lines).

The runner prints two lines a stage and one summary; library output goes to log.txt
(test_execution.py checks both); a long loop's progress is one tqdm bar redrawn in place on a
terminal, and at most one line a minute when the console is a pipe or a file."""
from __future__ import annotations

import io
import logging
import types

from runner import context
from runner.context import StageContext
from runner.spec import load_pipeline
from tests.runner.fake_repo import REPO


class _Clock:
    """A monotonic clock that moves one second each time it is read after ``tick`` is set."""

    def __init__(self):
        self.now, self.tick = 0.0, 0.0

    def monotonic(self) -> float:
        self.now += self.tick
        return self.now


def _twenty_minute_loop(tmp_path, monkeypatch, console) -> None:
    clock = _Clock()
    monkeypatch.setattr(context, "time", types.SimpleNamespace(monotonic=clock.monotonic))
    ctx = StageContext.for_test(tmp_path)
    ctx.console = console
    clock.tick = 1.0
    for _ in ctx.progress(range(1200), "iterations"):   # ~1 s an item: 20 minutes
        pass


def test_a_long_loop_prints_one_line_a_minute_to_a_pipe_and_more_to_the_log(tmp_path, monkeypatch, caplog):
    console = io.StringIO()   # not a terminal
    with caplog.at_level(logging.INFO, logger="stage.test"):
        _twenty_minute_loop(tmp_path, monkeypatch, console)
    lines = console.getvalue().splitlines()
    assert 15 <= len(lines) <= 21, lines
    assert all(ln.startswith("  [test] iterations ") and "ETA" in ln for ln in lines), lines
    logged = [r for r in caplog.records if r.name == "stage.test" and "iterations" in r.getMessage()]
    assert len(logged) >= 4 * len(lines), "the log gets the progress every progress_every_s"


def test_a_long_loop_on_a_terminal_is_one_bar_that_leaves_no_line(tmp_path, monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    console = Terminal()
    monkeypatch.delenv("RUNNER_NO_TQDM", raising=False)
    _twenty_minute_loop(tmp_path, monkeypatch, console)
    text = console.getvalue()
    assert "iterations" in text and "\n" not in text, repr(text[-300:])


def test_the_runner_lines_of_the_demo_fit_the_80_line_console():
    """Two lines a stage and the summary, plus make's echo of the command, leave room for the
    progress lines of the long loops (at most one a minute off a terminal, none left on one)."""
    stages = load_pipeline(REPO).order
    runner_lines = 2 * len(stages) + 1 + 1
    assert runner_lines <= 30, (len(stages), runner_lines)
