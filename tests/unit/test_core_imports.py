"""The core stays light: importing every module of `cfdash.core` loads none of the heavy or optional
packages (training, telemetry, the service, figures, Ray), and no file under cfdash/core imports torch."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cfdash.core

HEAVY = ("torch", "rerun", "viser", "fastapi", "uvicorn", "matplotlib", "ray")

PROBE = f"""
import importlib, pkgutil, sys
import cfdash.core
names = sorted(m.name for m in pkgutil.walk_packages(cfdash.core.__path__, "cfdash.core."))
for name in names:
    importlib.import_module(name)
heavy = sorted(h for h in {HEAVY!r} if h in sys.modules or any(m.startswith(h + ".") for m in sys.modules))
print(len(names))
print(",".join(heavy))
"""


def test_importing_every_core_module_loads_no_heavy_package():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    n, heavy = (out.stdout.splitlines() + [""])[:2]
    assert int(n) > 10
    assert heavy == "", f"cfdash.core imports {heavy}"


def test_no_core_file_imports_torch():
    root = Path(cfdash.core.__file__).parent
    pat = re.compile(r"^\s*(import\s+torch\b|from\s+torch\b)", re.M)
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py") if pat.search(p.read_text())]
    assert offenders == []
