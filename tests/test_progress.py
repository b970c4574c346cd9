"""The progress-bar policy: fast redraws on a terminal, one a minute into a log file."""

from __future__ import annotations

import io

from langtable import progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_redraws_every_second_and_a_log_every_minute(tmp_path):
    assert progress.redraw_interval(_Tty()) == progress.TERMINAL_INTERVAL_S == 1.0
    with open(tmp_path / "log", "w") as f:
        assert progress.redraw_interval(f) == progress.LOG_INTERVAL_S == 60.0
    assert progress.redraw_interval(object()) == progress.LOG_INTERVAL_S  # no isatty at all


def test_bar_into_a_pipe_uses_the_log_interval_and_can_be_disabled(capsys):
    bar = progress.progress_bar(10, "x", unit="ep")  # pytest's captured stderr is not a tty
    assert bar.mininterval == progress.LOG_INTERVAL_S and bar.total == 10 and bar.unit == "ep"
    assert bar.maxinterval >= progress.LOG_INTERVAL_S  # tqdm's 10 s default would redraw a log 6x as often
    bar.close()
    off = progress.progress_bar(10, "x", enabled=False)
    assert off.disable
    off.close()
