import io
import time

from torchrl_goalplan.training import progress_bar


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def _draws(out, n=60, pause=0.005, **kwargs):
    for _ in progress_bar(range(n), file=out, desc="t", **kwargs):
        time.sleep(pause)
    return out.getvalue()


def test_progress_bar_is_throttled_in_a_file():
    text = _draws(io.StringIO())
    # one draw at the start and one at the end, however many iterations
    assert text.count("\r") <= 3, text
    assert "60/60" in text and text.isascii()


def test_progress_bar_redraws_on_a_terminal():
    text = _draws(FakeTerminal(), mininterval=0.0)
    assert text.count("\r") > 10  # tqdm's normal behaviour is kept on a terminal


def test_progress_bar_explicit_interval_wins_in_a_file():
    text = _draws(io.StringIO(), n=30, pause=0.002, mininterval=0.0, miniters=1)
    assert text.count("\r") > 10
