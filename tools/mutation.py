"""Mutation testing of the modules where a silent bug moves a robot or corrupts a result.

``make mutation`` runs this (not CI: it takes a while). For each target below, mutmut 3
mutates one module (or only the named functions of it) and runs that module's fast test
subset against every mutant, one at a time (``--max-children 1``). The last line is::

    mutation score: K/N killed (P%)

Why a staging directory per target: mutmut names mutants by file path (``csp_core/x.py`` ->
module ``csp_core.x``) and puts ``mutants/`` first on ``sys.path``, which only works when the
package sits at the top of the directory it runs in. Our packages live one level down
(``core/csp_core``, ``protos/csp_protos``, ``server/csp_server``, ``client/csp_client``), so
each target gets a directory under ``--work`` holding a copy of its package, ``tests/``,
``pyproject.toml`` (for pytest's settings) and a ``setup.cfg`` with the ``[mutmut]`` section.
Nothing in the checkout is written. The other packages are imported from the editable install
as usual.

Focused targets (the server's auth checks, the codec's validation) mutate only the named
functions; ``create_app.denied`` style names select the lines of a nested function (mutmut
mutates the enclosing top-level function, and mutants outside those lines are not counted).

Survivors that are listed in docs/testing.md (by mutant name, in backticks) are equivalent
mutants with a documented reason; any other survivor is printed with its diff and makes the
exit status 1.

    python tools/mutation.py                 # every target
    python tools/mutation.py spectral noise  # some targets
    python tools/mutation.py --list
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "testing.md"
MUTANT_NAME = re.compile(r"`(csp_[a-z_]+\.[^`\s]+__mutmut_\d+)`")
# mutmut's exit-code meanings (mutmut.stats.status_by_exit_code)
KILLED = {1, 3, 24, -24, 152, 255, 36, 37}  # failed test, pytest error, timeout, type check
SURVIVED = {0}
NO_TESTS = {5, 33}


@dataclass(frozen=True)
class Target:
    """One mutmut run: ``file`` inside ``package`` (a folder of the checkout)."""

    package: str  # e.g. "core/csp_core"
    file: str  # e.g. "csp_core/spectral.py"
    tests: tuple[str, ...]  # the fast test subset
    # (qualified function, nested def or None): only these are counted; empty = the whole file
    functions: tuple[tuple[str, str | None], ...] = ()
    forkserver: bool = False  # tests that start grpc/zenoh: not fork-safe
    extra_args: tuple[str, ...] = field(default=())

    @property
    def module(self) -> str:
        return self.file.removesuffix(".py").replace("/", ".")


CORE = "core/csp_core"
CLIENT = "client/csp_client"
TARGETS: dict[str, Target] = {
    "spectral": Target(CORE, "csp_core/spectral.py", ("tests/test_spectral.py",)),
    "split_selection": Target(CORE, "csp_core/split_selection.py", ("tests/test_split_selection.py",)),
    "noise": Target(CORE, "csp_core/noise.py", ("tests/test_noise.py",)),
    "dataset": Target(CORE, "csp_core/dataset.py", ("tests/test_dataset.py",)),
    "bundle": Target(CORE, "csp_core/bundle.py", ("tests/test_bundle.py",)),
    "contract": Target(CORE, "csp_core/contract.py", ("tests/test_contract.py",)),
    "runtime": Target(CORE, "csp_core/runtime.py", ("tests/test_runtime.py",)),
    "codec": Target(
        "protos/csp_protos",
        "csp_protos/codec.py",
        ("tests/test_proto_codec.py",),
        # these two read the checkout around the package (protos/csp, the sources), not the codec
        extra_args=(
            "--deselect",
            "tests/test_proto_codec.py::test_no_pickle_and_no_top_level_csp_package",
            "--deselect",
            "tests/test_proto_codec.py::test_wire_names_stay_csp_v1_and_generated_code_is_current",
        ),
        functions=(
            ("from_tensor", None),
            ("spec_from_proto", None),
            ("ObservationSchema.__init__", None),
            ("ObservationSchema._check_keys", None),
            ("ObservationSchema.check_array", None),
            ("ObservationSchema.decode", None),
            ("ObservationSchema.check_mapping", None),
            ("decode_chunk", None),
        ),
    ),
    "reply_auth": Target("protos/csp_protos", "csp_protos/reply_auth.py", ("tests/test_server_auth.py",)),
    "auth_service": Target(
        "server/csp_server",
        "csp_server/service.py",
        ("tests/test_server_auth.py",),
        functions=(("PolicyService.authorized", None),),
    ),
    "auth_grpc": Target(
        "server/csp_server",
        "csp_server/grpc_transport.py",
        ("tests/test_server_auth.py",),
        functions=(("_Servicer._check", None), ("GrpcTransport.set_serving", None)),
        forkserver=True,
    ),
    "auth_http": Target(
        "server/csp_server",
        "csp_server/http_transport.py",
        ("tests/test_server_auth.py",),
        functions=(("create_app", "denied"),),
        forkserver=True,
    ),
    "auth_openpi": Target(
        "server/csp_server",
        "csp_server/openpi_transport.py",
        ("tests/test_server_auth.py",),
        functions=(("OpenpiTransport._process_request", None),),
        forkserver=True,
    ),
    "auth_zenoh": Target(
        "server/csp_server",
        "csp_server/zenoh_transport.py",
        ("tests/test_server_auth.py",),
        functions=(
            ("ZenohTransport._auth", None),
            ("ZenohTransport._tag", None),
            ("ZenohTransport._reply", None),
            ("ZenohTransport._publish", None),
        ),
        forkserver=True,
    ),
    # the robot client: what the arm is commanded (safety), when and what it executes (scheduler),
    # and how overlapping chunks are combined (merges)
    "safety": Target(CLIENT, "csp_client/safety.py", ("tests/test_client_safety.py",)),
    "scheduler": Target(CLIENT, "csp_client/scheduler.py", ("tests/test_client_scheduler.py",)),
    "merges": Target(CLIENT, "csp_client/merges.py", ("tests/test_client_merges.py",)),
    # issue 24: what a robot accepts from the network and from a new server, and what reaches it
    "zenoh_link": Target(
        CLIENT,
        "csp_client/transports/zenoh_link.py",
        (
            "tests/test_zenoh_link_verify.py",
            "tests/test_client_zenoh.py::test_query_mode_an_untagged_error_from_a_rogue_cancels_no_genuine_request",
        ),
        functions=(
            ("ZenohLink._on_sample", None),
            ("ZenohLink._on_reply", None),
            ("ZenohLink._verified", None),
        ),
    ),
    "mailbox": Target(
        CLIENT,
        "csp_client/mailbox.py",
        ("tests/test_client_mailbox.py",),
        functions=(("Mailbox.request", None), ("Mailbox._forget_old", None), ("Mailbox.deliver", None)),
    ),
    "link": Target(
        CLIENT,
        "csp_client/link.py",
        ("tests/test_client_failover.py",),
        functions=(("policy_shape_change", None), ("same_policy_shape", None)),
        extra_args=("-m", "not slow"),
    ),
    "failover": Target(
        CLIENT,
        "csp_client/failover.py",
        # the scripted links first: they fail in milliseconds where the live-loop tests take seconds
        ("tests/test_client_failover_mutants.py", "tests/test_client_failover.py"),
        extra_args=("-m", "not slow"),
    ),
    "engine_guard": Target(
        "server/csp_server",
        "csp_server/engine.py",
        (
            "tests/test_server_engine.py",
            # the version a remote backend computed with, on each chunk
            "tests/test_triton_backend.py::test_the_engine_reports_the_triton_version_on_every_chunk",
        ),
        functions=(("PolicyEngine._results", None),),
    ),
    "convert": Target(
        CORE,
        "csp_core/formats/convert.py",
        ("tests/test_data_lerobot.py", "tests/test_untrusted_files_hdf5.py"),
    ),
    "triton_breaker": Target(
        "server/csp_server",
        "csp_server/triton/backend.py",
        ("tests/test_triton_backend.py",),
        functions=(
            ("_Host.routable", None),
            ("TritonBackend._succeeded", None),
            ("TritonBackend._failed", None),
            ("TritonBackend._open", None),
        ),
    ),
    "augment": Target(
        "training/csp_training",
        "csp_training/data.py",
        ("tests/test_vision_data.py",),
        functions=(("random_shift", None),),
    ),
}

SEP = "ǁ"  # mutmut's class separator in mangled names: xǁClassǁmethod


def mangled(qualname: str) -> str:
    if "." in qualname:
        cls, meth = qualname.split(".", 1)
        return f"x{SEP}{cls}{SEP}{meth}"
    return f"x_{qualname}"


def nested_lines(source: str, outer: str, inner: str) -> tuple[int, set[int]]:
    """(first line of the top-level ``outer``, lines of the nested def ``inner``)."""
    tree = ast.parse(source)
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == outer:
            for sub in ast.walk(node):
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)) and sub.name == inner:
                    return node.lineno, set(range(sub.lineno, sub.end_lineno + 1))
    raise SystemExit(f"no nested function {outer}.{inner}")


def write_stage(name: str, t: Target, work: Path) -> Path:
    stage = work / name
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    pkg = Path(t.package).name
    shutil.copytree(ROOT / t.package, stage / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copytree(ROOT / "tests", stage / "tests", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy2(ROOT / "pyproject.toml", stage / "pyproject.toml")

    def lines(key: str, values: list[str]) -> str:
        return f"{key} =\n" + "".join(f"    {v}\n" for v in values)

    cfg = (
        "[mutmut]\n"
        + lines("source_paths", [pkg])
        + lines("only_mutate", [t.file])
        + lines("pytest_add_cli_args_test_selection", list(t.tests))
        + lines("pytest_add_cli_args", ["-p", "no:cacheprovider", *t.extra_args])
        + f"process_isolation = {'forkserver' if t.forkserver else 'fork'}\n"
        + "use_git_change_detection = false\n"
        + "use_setproctitle = false\n"
    )
    (stage / "setup.cfg").write_text(cfg)
    return stage


# Run inside the stage: every mutant's status and, for the ones asked for, its diff.
_REPORT = r"""
import json, sys
from mutmut.mutation.data import SourceFileMutationData
from mutmut.mutation.diff_apply import get_diff_for_mutant
path, want = sys.argv[1], set(json.loads(sys.argv[2]))
m = SourceFileMutationData(path=path)
m.load()
out = {}
for k, v in m.exit_code_by_key.items():
    out[k] = [v, get_diff_for_mutant(k, path=path) if (want == {"*"} or k in want) else ""]
print(json.dumps(out))
"""


def report(stage: Path, t: Target, env: dict, diffs: str | list[str]) -> dict[str, list]:
    out = subprocess.run(
        [sys.executable, "-c", _REPORT, t.file, json.dumps(diffs if isinstance(diffs, list) else [diffs])],
        cwd=stage,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


def changed_line(diff: str, first_line: int) -> int | None:
    """Absolute source line of a mutant's first changed line (diff of the whole function)."""
    m = re.search(r"^@@ -(\d+)", diff, re.M)
    if not m:
        return None
    line = int(m.group(1))
    for text in diff.split("\n")[3:]:
        if text.startswith("@@"):
            line = int(re.match(r"@@ -(\d+)", text).group(1))
            continue
        if text.startswith("-"):
            return first_line + line - 1
        if not text.startswith("+"):
            line += 1
    return None


def run_target(name: str, t: Target, work: Path, env: dict, log: Path) -> dict | None:
    stage = write_stage(name, t, work)
    patterns = [f"{t.module}.{mangled(q)}__mutmut_*" for q, _ in t.functions]
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", "1", *patterns]
    start = time.monotonic()
    with log.open("w") as f:
        proc = subprocess.run(cmd, cwd=stage, env=env, stdout=f, stderr=subprocess.STDOUT)
    seconds = time.monotonic() - start
    if proc.returncode != 0:
        tail = log.read_text().splitlines()[-15:]
        print(f"{name}: mutmut failed (exit {proc.returncode}); see {log}\n" + "\n".join(tail), flush=True)
        return None

    nested = [(q, inner) for q, inner in t.functions if inner]
    results = report(stage, t, env, "*" if nested else [])
    if t.functions:
        keep = {}
        source = (stage / t.file).read_text()
        for key, (code, diff) in results.items():
            fn = key[len(t.module) + 1 :].partition("__mutmut_")[0]
            for q, inner in t.functions:
                if fn != mangled(q):
                    continue
                if inner is None:
                    keep[key] = [code, diff]
                else:
                    first, wanted = nested_lines(source, q, inner)
                    if changed_line(diff, first) in wanted:
                        keep[key] = [code, diff]
        results = keep
    survivors = sorted(k for k, (code, _) in results.items() if code not in KILLED)
    if survivors and not nested:
        diffs = report(stage, t, env, survivors)
        for k in survivors:
            results[k][1] = diffs[k][1]
    return {"results": results, "survivors": survivors, "seconds": seconds}


def documented() -> set[str]:
    return set(MUTANT_NAME.findall(DOC.read_text())) if DOC.exists() else set()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("targets", nargs="*", help=f"default: all ({', '.join(TARGETS)})")
    ap.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "csp-mutation"))
    ap.add_argument("--list", action="store_true", help="list the targets and their tests")
    ap.add_argument("--json", help="also write every mutant's status to this file")
    ap.add_argument(
        "--tests",
        action="append",
        default=[],
        metavar="TARGET=FILE[,FILE]",
        help="run TARGET against other tests (e.g. to measure an older test suite)",
    )
    args = ap.parse_args(argv)
    if args.list:
        for name, t in TARGETS.items():
            only = ", ".join(q + (f".{i}" if i else "") for q, i in t.functions) or "whole file"
            print(f"{name:16s} {t.package}/{Path(t.file).name} [{only}] <- {' '.join(t.tests)}")
        return 0
    unknown = [n for n in args.targets if n not in TARGETS]
    if unknown:
        ap.error(f"unknown target(s) {unknown}; choose from {', '.join(TARGETS)}")
    names = args.targets or list(TARGETS)
    targets = dict(TARGETS)
    for spec in args.tests:
        name, _, files = spec.partition("=")
        if name not in targets or not files:
            ap.error(f"--tests {spec!r}: expected TARGET=FILE[,FILE]")
        targets[name] = replace(targets[name], tests=tuple(files.split(",")))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "CSP_ORT_THREADS": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    equivalent = documented()
    total_k = total_n = 0
    unexplained: dict[str, str] = {}
    everything: dict[str, dict] = {}
    failed: list[str] = []
    for name in names:
        t = targets[name]
        r = run_target(name, t, work, env, work / f"{name}.log")
        if r is None:
            failed.append(name)
            continue
        res = r["results"]
        n = len(res)
        k = sum(1 for code, _ in res.values() if code in KILLED)
        eq = [s for s in r["survivors"] if s in equivalent]
        bad = [s for s in r["survivors"] if s not in equivalent]
        for s in bad:
            unexplained[s] = res[s][1]
        total_k += k
        total_n += n
        everything[name] = {key: code for key, (code, _) in res.items()}
        pct = 100.0 * k / n if n else 100.0
        print(
            f"{name:16s} {k:4d}/{n:<4d} killed ({pct:5.1f}%)  survived {len(r['survivors'])}"
            f" (documented equivalent {len(eq)})  {r['seconds']:.0f} s",
            flush=True,
        )
    for key, diff in sorted(unexplained.items()):
        print(f"\nSURVIVED, not in docs/testing.md: {key}\n{diff}")
    if args.json:
        Path(args.json).write_text(json.dumps(everything, indent=1, sort_keys=True))
    if failed:
        print(f"targets that did not run (not counted): {', '.join(failed)}")
    pct = 100.0 * total_k / total_n if total_n else 100.0
    print(f"mutation score: {total_k}/{total_n} killed ({pct:.1f}%)")
    return 1 if unexplained or failed else 0


if __name__ == "__main__":
    with contextlib.suppress(OSError):
        os.nice(10)
    sys.exit(main())
