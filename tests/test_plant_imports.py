"""The real-time plant imports no integrator: scipy.integrate is the reference simulator's."""

from __future__ import annotations

import subprocess
import sys

CHECK = (
    "import plant.process, sys; "
    "assert not any(m.startswith('scipy.integrate') for m in sys.modules)"
)


def test_the_plant_process_does_not_import_scipy_integrate():
    done = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
