"""Progress of long work where stderr is a log, not a terminal (CI, cron, a redirected run)."""

from __future__ import annotations

import re

from tacpat import progress


def test_long_work_into_a_log_says_how_far_it_is_about_every_tenth(capsys, monkeypatch):
    monkeypatch.setattr(progress, "LOG_AFTER_S", 0.0)  # as if the work had run long already
    with progress.progress_bar("evaluate default", 50) as advance:
        for _ in range(50):
            advance()
    lines = capsys.readouterr().err.splitlines()
    assert [re.match(r"evaluate default: (\d+)/50 ", ln).group(1) for ln in lines[:-1]] == \
        [str(k) for k in range(5, 50, 5)]
    assert re.fullmatch(r"evaluate default: done 50/50 \(100 %\), \d+ s", lines[-1])
    assert "s left" in lines[0]


def test_short_work_and_disabled_progress_stay_silent(capsys):
    with progress.progress_bar("quick", 1000) as advance:  # done well within LOG_AFTER_S
        for _ in range(1000):
            advance()
    with progress.progress_bar("off", 3, enabled=False) as advance:
        advance(3)
    assert capsys.readouterr().err == ""


def test_work_of_unknown_size_counts_in_hundreds(capsys, monkeypatch):
    monkeypatch.setattr(progress, "LOG_AFTER_S", 0.0)
    items = list(progress.track(iter(range(250)), "capturing"))
    assert items == list(range(250))
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split(",")[0] for ln in lines] == ["capturing: 100", "capturing: 200", "capturing: done 250"]
