"""PyBullet is imported in one place: quietly, and with a clear error when it is missing."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stackgrasp.errors import StackgraspError
from stackgrasp.simulation.bullet import import_pybullet


def test_missing_pybullet_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # what an uninstalled module looks like to import
    with pytest.raises(StackgraspError, match=r"pip install 'stackgrasp\[sim\]'"):
        import_pybullet()


def test_import_banner_is_silenced_and_stderr_restored():
    pytest.importorskip("pybullet")
    code = (
        "import sys; from stackgrasp.simulation.bullet import import_pybullet; "
        "pb = import_pybullet(); assert import_pybullet() is pb and pb.DIRECT == 2; "
        "sys.stderr.write('after\\n'); print('out')"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stderr == "after\n" and res.stdout == "out\n"  # no "pybullet build time: ..." banner
