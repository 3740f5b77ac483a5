"""The ``hitchfit`` dispatcher itself: behaviour every sub-command shares."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from model.formats import write_run
from model.run import RawRun

HITCHFIT = str(Path(sys.executable).with_name("hitchfit"))


def test_a_reader_that_leaves_early_gets_no_traceback(tmp_path):
    t = np.arange(400) * 0.025
    raw = RawRun("x", "memory", ("Vx", "Ax"), (None, None),
                 np.column_stack([np.full(400, 80.0), np.zeros(400)]), t)
    # Enough output to outlast the pipe buffer, so a write after the reader left really fails.
    paths = [str(write_run(raw, tmp_path / f"BR20{i:03d}.csv", "csv-native")[0]) for i in range(300)]
    proc = subprocess.Popen([HITCHFIT, "inspect", *paths],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=60) == 141
    assert first.strip() == b"BR20000"
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_unknown_command_is_a_usage_error():
    proc = subprocess.run([HITCHFIT, "frobnicate"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "invalid choice: 'frobnicate'" in proc.stderr
