"""``make demo`` (until the robot client lands): the data side of the method, end to end.

Records noisy scripted demonstrations of a precision task, draws their DCT power spectrum
with the chosen split, and replays them with high frequencies removed, printing each
``csp-sim`` command before running it so the demo doubles as a tutorial. Outputs go to
``demo_out/``; a second run reuses the recorded dataset.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from contextlib import redirect_stdout
from io import StringIO
from pathlib import Path

from csp_sim.cli import main as csp_sim

OUT = Path("demo_out")
TASK = "press_key"
EPISODES = 16
CHUNK = 16
CUTS = "0,4,8,11,13,15"


def run(command: str) -> dict:
    """Run one csp-sim command in-process, echo it, and return its JSON summary."""
    print(f"$ csp-sim {command}", flush=True)
    buf = StringIO()
    with redirect_stdout(buf):
        code = csp_sim([*shlex.split(command), "--json"])
    if code != 0:
        raise SystemExit(code)
    return json.loads(buf.getvalue().strip().splitlines()[-1])


def main() -> int:
    OUT.mkdir(exist_ok=True)
    start = time.perf_counter()
    data = OUT / f"{TASK}_low.hdf5"
    if data.exists():
        print(f"reusing {data} (delete it to record again)")
    else:
        rec = run(f"record --task {TASK} --episodes {EPISODES} --noise low --seed 0 --out {data} --workers 2")
        print(f"  kept {rec['episodes_kept']}/{rec['episodes_attempted']} episodes ({rec['instruction']!r})")
    spec = run(f"spectrum --dataset {data} --chunk {CHUNK} --plot {OUT / 'spectrum.png'}")
    print(f"  energy cutoff {spec['energy_cutoff']}, elbow {spec['elbow']} -> split {spec['split']}")
    plot = OUT / "truncation.png"
    trunc = run(f"truncate --dataset {data} --chunk {CHUNK} --cut {CUTS} --workers 2 --plot {plot}")
    print(f"\n{'removed':>8} {'success':>8} {'median error':>13}")
    for r in trunc["results"]:
        e = r["precision_error_median"]
        err = "-" if e is None else f"{1000 * e:.1f} mm"
        print(f"{r['cut']:>5}/{CHUNK} {r['success_rate']:>8.2f} {err:>13}")
    print(
        f"\nReplay with all {CHUNK} coefficients reproduces every demo: {trunc.get('replay_exact')}.\n"
        f"Figures: {OUT / 'spectrum.png'}, {OUT / 'truncation.png'}  ({time.perf_counter() - start:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
