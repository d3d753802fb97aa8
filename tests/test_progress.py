"""The progress bar and status lines: in-place redraws on a terminal only, plain lines in logs, silenced by
ARJ_PROGRESS=0."""
import io

from arj.progress import Progress, status


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_log_stream_gets_plain_lines_and_the_final_state(monkeypatch):
    monkeypatch.delenv("ARJ_PROGRESS", raising=False)
    buf = io.StringIO()
    with Progress(total=5, desc="train", stream=buf) as bar:
        for _ in range(5):
            bar.update(postfix="loss=0.1")
    text = buf.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.strip().splitlines()
    assert lines[-1].startswith("train [########################] 5/5") and lines[-1].endswith("loss=0.1")
    status("uq1d", "training", stream=buf)
    assert buf.getvalue().endswith("uq1d: training\n")


def test_terminal_redraws_in_place_and_env_silences(monkeypatch):
    monkeypatch.delenv("ARJ_PROGRESS", raising=False)
    tty = _Tty()
    with Progress(total=2, desc="x", stream=tty) as bar:
        bar.update(2)
    status("ringpeg", "ood sets", stream=tty)
    assert tty.getvalue().count("\r") >= 2 and tty.getvalue().rstrip("\x1b[K").endswith("ringpeg: ood sets")
    monkeypatch.setenv("ARJ_PROGRESS", "0")
    quiet = io.StringIO()
    with Progress(total=2, desc="x", stream=quiet) as bar:
        bar.update(2)
    status("uq1d", "x", stream=quiet)
    assert quiet.getvalue() == ""
