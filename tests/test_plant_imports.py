"""The real-time plant imports no integrator: scipy.integrate is the reference simulator's."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CHECK = (
    "import plant.process, sys; "
    "assert not any(m.startswith('scipy.integrate') for m in sys.modules)"
)


def test_the_plant_process_does_not_import_scipy_integrate():
    done = subprocess.run(
        [sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr


# The plant takes the firmware's pure functions and shared vocabulary (the faults, and how a
# live fault is written down for the processes it hits), nothing of its runtime.
PLANT_MAY_IMPORT = (
    "agent_fw.adaptive", "agent_fw.control_law", "agent_fw.faults", "agent_fw.live_faults",
)  # fmt: skip


def agent_fw_imports(source: str) -> set[str]:
    """The agent_fw modules a module's source imports."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = (
                [node.module]
                if node.module != "agent_fw"
                else [f"agent_fw.{a.name}" for a in node.names]
            )
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found.update(n for n in names if n == "agent_fw" or n.startswith("agent_fw."))
    return found


def test_the_plant_imports_of_agent_fw_only_its_pure_functions_and_the_fault_vocabulary():
    root = Path(__file__).resolve().parents[1] / "plant"
    used = {p.name: agent_fw_imports(p.read_text()) for p in sorted(root.glob("*.py"))}
    assert "agent_fw.faults" in used["actuators.py"]
    for name, modules in used.items():
        assert modules <= set(PLANT_MAY_IMPORT), f"plant/{name} imports {sorted(modules)}"
    assert agent_fw_imports("from agent_fw import firmware\n") == {"agent_fw.firmware"}
