"""The built wheel installs callbacks/ and datamodules/ as coirl.callbacks and coirl.datamodules."""

from __future__ import annotations

import subprocess
import sys
import zipfile

from tests.conftest import REPO


def test_wheel_contains_subpackages(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("coirl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("coirl/cli.py", "coirl/callbacks/competition.py", "coirl/datamodules/nuscenes.py",
              "coirl/datamodules/synth/generate.py", "coirl/datamodules/schema.py"):
        assert f in names, f
    assert not any(n.startswith(("callbacks/", "datamodules/")) for n in names), "a global top-level package leaked"
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "coirl = coirl.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()
