"""A local ``tritonserver`` from the ``nvidia-pytriton`` wheel: tests, benchmarks, ``csp-triton serve``.

The wheel ships a real Triton server (``pytriton/tritonserver/bin/tritonserver``, 2.51) with
the Python backend, and runs on CPU on glibc >= 2.35 machines. Its pieces need arranging:

* the Python backend's stub for this Python (``python_backend_stubs/3.X/
  triton_python_backend_stub``) belongs beside ``backends/python/libtriton_python.so``: a
  backend directory is made of symlinks (the stub finds its bundled libraries through its
  real path);
* the stub embeds the *system's* ``libpython3.X``, and a model's ``EXECUTION_ENV_PATH``
  points at a virtualenv with onnxruntime and ``numpy<2`` (:func:`make_stub_env`; numpy 2
  makes that stub fail every response).

Only the files of the wheel are used: its own Python package (which pins ``numpy<2``) is
never imported, so it installs with ``--no-deps`` beside this project's numpy 2.

Every process listens on loopback only, with HTTP and metrics off unless asked for.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["TritonInstall", "TritonProcess", "find_install", "make_stub_env", "stub_env_ok"]

_MIN_GLIBC = (2, 35)


@dataclass
class TritonInstall:
    root: Path  # .../pytriton/tritonserver
    python: str  # "3.11": the stub (and the system libpython) this install uses

    @property
    def binary(self) -> Path:
        return self.root / "bin" / "tritonserver"

    @property
    def stub(self) -> Path:
        return self.root / "python_backend_stubs" / self.python / "triton_python_backend_stub"

    def backend_dir(self, where: Path) -> Path:
        """A ``--backend-directory`` whose ``python/`` has the library, the utils and this stub."""
        py = where / "backends" / "python"
        py.mkdir(parents=True, exist_ok=True)
        src = self.root / "backends" / "python"
        for f in (src / "libtriton_python.so", src / "triton_python_backend_utils.py", self.stub):
            link = py / f.name
            if not link.exists():
                link.symlink_to(f)
        return where / "backends"


def _glibc() -> tuple[int, int]:
    try:
        text = os.confstr("CS_GNU_LIBC_VERSION") or ""
        major, minor = text.split()[-1].split(".")[:2]
        return int(major), int(minor)
    except (ValueError, OSError, IndexError):
        return (0, 0)


def find_install(python: str | None = None) -> tuple[TritonInstall | None, str]:
    """The wheel's Triton, or ``(None, why it cannot run here)``.

    ``python``: the stub's Python version ("3.11"; default this interpreter's). The system
    must have that ``libpython3.X.so.1.0``: the stub links it.
    """
    python = python or f"{sys.version_info.major}.{sys.version_info.minor}"
    if sys.platform != "linux":
        return None, "the nvidia-pytriton tritonserver is a Linux x86-64 binary"
    glibc = _glibc()
    if glibc < _MIN_GLIBC:
        return None, f"the nvidia-pytriton tritonserver needs glibc >= 2.35 (this machine: {glibc})"
    spec = importlib.util.find_spec("pytriton")  # locates the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return (
            None,
            "nvidia-pytriton is not installed (pip install --no-deps -c constraints/dev.txt nvidia-pytriton)",
        )
    install = TritonInstall(Path(next(iter(spec.submodule_search_locations))) / "tritonserver", python)
    if not install.binary.is_file():
        return None, f"{install.binary} is missing (is this the nvidia-pytriton wheel?)"
    if not install.stub.is_file():
        return None, f"the nvidia-pytriton wheel has no Python backend stub for Python {python}"
    if system_python(python) is None:
        return None, f"the stub embeds the system's Python {python}, and there is no libpython{python}.so.1.0"
    return install, ""


def system_python(python: str) -> str | None:
    """The system interpreter whose ``libpython`` the stub loads (``/usr/bin/python3.X``)."""
    import ctypes.util

    if ctypes.util.find_library(f"python{python}") is None:
        return None
    for candidate in (f"/usr/bin/python{python}", f"/usr/local/bin/python{python}"):
        if Path(candidate).is_file():
            return candidate
    return shutil.which(f"python{python}")


def stub_env_ok(path: str | os.PathLike[str]) -> bool:
    return (Path(path) / ".csp-stub-env").is_file()


def make_stub_env(
    out: str | os.PathLike[str], python: str | None = None, onnxruntime_version: str | None = None
) -> Path:
    """A virtualenv for the Python backend's ``EXECUTION_ENV_PATH``: onnxruntime and ``numpy<2``.

    Made with the system interpreter the stub embeds (same minor version), so its
    site-packages fit. Installs from the package index (pip); reuses a finished one.
    """
    out = Path(out)
    if stub_env_ok(out):
        return out
    python = python or f"{sys.version_info.major}.{sys.version_info.minor}"
    base = system_python(python)
    if base is None:
        raise RuntimeError(f"no system Python {python} with libpython{python}.so.1.0 to base the stub env on")
    if onnxruntime_version is None:
        try:
            from importlib.metadata import version

            onnxruntime_version = version("onnxruntime")
        except Exception:
            onnxruntime_version = ""
    if out.exists():
        shutil.rmtree(out)
    subprocess.run([base, "-m", "venv", str(out)], check=True)
    ort = f"onnxruntime=={onnxruntime_version}" if onnxruntime_version else "onnxruntime"
    subprocess.run(
        [
            str(out / "bin" / "python"),
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "numpy<2",
            ort,
        ],
        check=True,
    )
    (out / ".csp-stub-env").write_text(f"numpy<2 {ort}\n")
    return out


class TritonProcess:
    """One ``tritonserver`` subprocess on loopback ports, in its own process group.

    ``kill()`` is a crash (SIGKILL to the server only; its stub processes notice the parent
    is gone and exit); ``stop()`` is a graceful SIGTERM, then the whole group.
    """

    def __init__(
        self,
        repository: str | os.PathLike[str],
        *,
        grpc_port: int,
        http_port: int | None = None,
        metrics_port: int | None = None,
        install: TritonInstall | None = None,
        address: str = "127.0.0.1",
        log_path: str | os.PathLike[str] | None = None,
        poll_secs: int | None = None,
        extra_args: list[str] | None = None,
    ) -> None:
        if install is None:
            install, why = find_install()
            if install is None:
                raise RuntimeError(why)
        self.install = install
        self.repository = Path(repository)
        self.grpc_port = grpc_port
        self.http_port = http_port
        self.metrics_port = metrics_port
        self.address = address
        self.log_path = Path(log_path) if log_path else None
        self.poll_secs = poll_secs
        self.extra_args = list(extra_args or [])
        self.proc: subprocess.Popen[bytes] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._log: Any = None

    @property
    def url(self) -> str:
        return f"{self.address}:{self.grpc_port}"

    def command(self, backend_dir: Path) -> list[str]:
        cmd = [
            str(self.install.binary),
            f"--model-repository={self.repository}",
            f"--backend-directory={backend_dir}",
            f"--grpc-address={self.address}",
            f"--grpc-port={self.grpc_port}",
            "--model-load-thread-count=1",
            "--exit-timeout-secs=5",
            "--strict-readiness=true",
            "--log-verbose=0",
        ]
        if self.http_port is None:
            cmd.append("--allow-http=false")
        else:
            cmd += [f"--http-address={self.address}", f"--http-port={self.http_port}"]
        if self.metrics_port is None:
            cmd.append("--allow-metrics=false")
        else:
            cmd += [f"--metrics-address={self.address}", f"--metrics-port={self.metrics_port}"]
        if self.poll_secs:
            cmd += ["--model-control-mode=poll", f"--repository-poll-secs={self.poll_secs}"]
        return cmd + self.extra_args

    def start(self) -> TritonProcess:
        self._tmp = tempfile.TemporaryDirectory(prefix="csp-triton-")
        backends = self.install.backend_dir(Path(self._tmp.name))
        out = self.log_path or Path(self._tmp.name) / "tritonserver.log"
        self.log_path = out
        self._log = open(out, "ab")  # noqa: SIM115 - closed in stop()
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")
        self.proc = subprocess.Popen(
            self.command(backends),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        return self

    def wait_ready(self, models: list[str] | None = None, timeout: float = 60.0) -> None:
        """Until the server (and ``models``) are ready over gRPC; raises with the log's tail."""
        import tritonclient.grpc as grpcclient

        client = grpcclient.InferenceServerClient(self.url)
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                if self.proc is not None and self.proc.poll() is not None:
                    raise RuntimeError(f"tritonserver exited with {self.proc.returncode}:\n{self.log_tail()}")
                try:
                    if client.is_server_ready(client_timeout=1.0) and all(
                        client.is_model_ready(m, client_timeout=1.0) for m in models or []
                    ):
                        return
                except Exception:
                    pass
                time.sleep(0.2)
        finally:
            client.close()
        raise RuntimeError(f"tritonserver not ready within {timeout:g} s:\n{self.log_tail()}")

    def log_tail(self, n: int = 30) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL the server process alone: a crash, as a dying host looks to the gateway."""
        if self.alive:
            assert self.proc is not None
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 15.0) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            # stubs left behind by a killed server: the process group is ours alone
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> TritonProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
