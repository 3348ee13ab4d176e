"""Build hook: generate the gRPC/protobuf Python code before packages are collected.

Everything else about the distribution lives in ``pyproject.toml``; this file exists only
because generating code is a build step. The generated modules (``protos/csp_protos/v1/
*_pb2*.py``) are never committed: the ``build_py`` step below runs ``grpcio-tools`` (pinned
in ``[build-system].requires`` to the same version as the ``grpcio`` runtime, since generated
code refuses an older runtime) for wheels and for editable installs alike. The recipe itself
is ``protos/csp_protos/_generate.py``, loaded by path because nothing is installed yet.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

_GENERATOR = Path(__file__).resolve().parent / "protos" / "csp_protos" / "_generate.py"


def _generate_protos() -> None:
    spec = importlib.util.spec_from_file_location("_csp_protos_generate", _GENERATOR)
    if spec is None or spec.loader is None:
        raise RuntimeError(f"cannot load {_GENERATOR}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.generate()


class BuildPyWithProtos(build_py):
    """``build_py`` that first generates the protobuf modules into the source tree.

    Generating into the source tree (not only ``build_lib``) is what makes editable installs
    work: their import finder maps ``csp_protos`` to ``protos/csp_protos``.
    """

    def run(self) -> None:
        _generate_protos()
        super().run()


setup(cmdclass={"build_py": BuildPyWithProtos})
