"""`make flash` without PlatformIO stops at once with a message that says what to install."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_make_flash_without_pio_says_to_install_platformio_and_exits_2(tmp_path):
    # An empty PATH: the recipe's shell is /bin/bash by its full name, and no pio can be found.
    done = subprocess.run([shutil.which("make"), "--no-print-directory", "flash"], cwd=REPO,
                          env={"PATH": str(tmp_path)}, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "make flash: PlatformIO's pio is not on PATH" in done.stderr
    assert "pipx install platformio" in done.stderr
