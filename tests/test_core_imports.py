"""The shared core stays light: the server and the robot client import it without torch or mujoco."""

import subprocess
import sys

CORE_MODULES = ["spectral", "split_selection", "noise", "dataset", "bundle", "cli"]


def test_core_imports_neither_torch_nor_mujoco():
    code = (
        "import sys\n"
        + "".join(f"import csp_core.{m}\n" for m in CORE_MODULES)
        + "bad = [m for m in ('torch', 'mujoco', 'onnxruntime', 'grpc') if m in sys.modules]\n"
        + "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == ""
