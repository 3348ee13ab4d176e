"""``csp-client`` on the fake arms, for ``test_client_panda_sigint`` (run as a subprocess).

``python panda_sigint_child.py KIND OUT``: the CLI's own ``main`` (its signal handling and exit
codes), the in-process policy, the fake arm of ``KIND`` on the real clock homing slowly to
``FAR_HOME``. Prints ``HOMING`` once the homing motion has started; at exit writes what the
fake arm saw (its event log on the monotonic clock, the joints then and 0.3 s later) to OUT
as JSON and exits with the CLI's code.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from support.panda_harness import arm_spec, fake_backend_factory, patched, served
from test_client_panda_contact import FAR_HOME, push_policy

from csp_client import cli
from csp_client.runner import run_client


def _arm(kind: str, backend) -> object:
    return backend.robot if kind == "franky" else backend.panda


def _announce(kind: str, made: list) -> None:
    """Print HOMING when the fake arm has its homing motion (franky) or controller (panda_py)."""
    for _ in range(6000):
        if made:
            fake = _arm(kind, made[0])
            if fake.motions if kind == "franky" else fake.controllers:
                print("HOMING", flush=True)
                return
        time.sleep(0.005)


def main() -> int:
    kind, out = sys.argv[1], Path(sys.argv[2])
    made: list = []
    link_kw = served(push_policy, arm_spec())
    cli.run_client = lambda opts, **kw: run_client(opts, **kw, **link_kw)
    threading.Thread(target=_announce, args=(kind, made), daemon=True).start()
    home = ",".join(str(v) for v in FAR_HOME)
    argv = ["--robot", "panda", "--server", "fake://", "--panda-backend", kind, "--episodes", "2",
            "--max-steps", "40", "--home", home, "--json"]  # fmt: skip
    with patched(make_backend=fake_backend_factory(made, time_scale=0.0, read_s=0.0)):
        code = cli.main(argv)
    fake = _arm(kind, made[0])
    q_end = [float(v) for v in fake.q]
    time.sleep(0.3)
    record = {
        "code": code,
        "log": [[t, str(e), x[0] if x and isinstance(x[0], str) else ""] for t, e, *x in fake.log],
        "controllers": [type(c).__name__ for c in getattr(fake, "controllers", [])],
        "motions": [type(m).__name__ for m, _ in getattr(fake, "motions", [])],
        "q_end": q_end,
        "q_later": [float(v) for v in fake.q],
    }
    out.write_text(json.dumps(record))
    return code


if __name__ == "__main__":
    sys.exit(main())
