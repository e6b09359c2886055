"""Progress off a terminal: `iga train` says how it is doing in a log file, one line per interval."""

from __future__ import annotations

import io
import re

from iga_jax.progress import Reporter


def test_reporter_prints_lines_off_a_terminal():
    out = io.StringIO()  # not a TTY
    r = Reporter(100, 0, "train tiny", file=out)
    for s in range(1, 41):
        r.update(s, 0.5)
    line = r.line({"kld": 1.25, "n": 8, "flag": True})
    assert out.getvalue() == line + "\n"
    assert re.fullmatch(r"train tiny: step 40/100 loss 0\.5000 val_kld 1\.25 val_n 8 [\d.]+ steps/s ETA \d+:\d\d:\d\d", line), line
    r.close()


def test_reporter_is_quiet_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    r = Reporter(10, 0, "t", file=Tty())
    r.update(1, 0.1)
    assert r.line({"kld": 1.0}) is None
    r.close()
