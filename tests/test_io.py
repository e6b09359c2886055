"""The atomic writers and the sweep that a resumed job runs over a killed run's leftovers."""

import os
import signal
import subprocess
import sys
import textwrap

from iga_jax import io


def test_a_writer_killed_between_mkstemp_and_replace_leaves_only_what_sweep_stale_removes(tmp_path):
    # SIGKILL lands where no `except` can run: the temp file stays (what CI once caught in .jobs/).
    code = textwrap.dedent(
        f"""
        import os, signal, tempfile
        from iga_jax import io
        real = os.replace
        def die(src, dst):
            os.kill(os.getpid(), signal.SIGKILL)
        os.replace = die
        io.atomic_write_json({str(tmp_path / "job.json")!r}, {{"done": True}})
        """
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=os.getcwd(), capture_output=True)
    assert r.returncode == -signal.SIGKILL
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len(left) == 1 and left[0].startswith(".job.json.") and left[0].endswith(".tmp"), left
    (tmp_path / ".tmp-scene-123").mkdir()
    (tmp_path / ".tmp-scene-123" / "rgb.png").write_bytes(b"half")
    io.atomic_write_json(tmp_path / "kept.json", [1])  # finished writes and ordinary files stay
    (tmp_path / ".hidden").write_text("not a temp file")
    (tmp_path / "sub").mkdir()
    assert io.sweep_stale(tmp_path) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "kept.json", "sub"]
    assert io.sweep_stale(tmp_path / "missing") == 0
