"""Progress output: tqdm's bar on a terminal, a few plain lines in a log."""

import io

from perfception.progress import Progress


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_log_gets_one_line_per_ten_percent_and_no_carriage_returns():
    log = io.StringIO()
    bar = Progress(200, "fit", stream=log)
    for i in range(200):
        bar.update(postfix=f"loss {i}")
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()
    assert 10 <= len(lines) <= 12
    assert lines[-1].startswith("fit 200/200 (100.0%)") and lines[-1].endswith("loss 199")


def test_a_terminal_gets_tqdm_redrawn_in_place():
    term = Terminal()
    bar = Progress(50, "init: frames", stream=term, initial=10)
    for _ in range(40):
        bar.update()
    bar.close()
    out = term.getvalue()
    assert "\r" in out and "init: frames" in out and "50/50" in out


def test_disabled_writes_nothing():
    for stream in (io.StringIO(), Terminal()):
        bar = Progress(10, "x", stream=stream, enabled=False)
        bar.update(10)
        bar.close()
        assert stream.getvalue() == ""
