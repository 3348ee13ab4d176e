"""Optional extras that ``make test`` installs in environments of their own.

``make test-lang`` (``.venv-lang``) and ``make test-lerobot`` (``.venv-lerobot``) run the
tests that need them there, with ``CSP_EXTRAS_INSTALLED`` naming the extra: in that
environment a missing package is a failure, never a skip. Where the Makefile could not have
the package at all it says why in ``CSP_<EXTRA>_UNAVAILABLE``, and the test skips with that.
"""

from __future__ import annotations

import os

import pytest


def missing(extra: str, what: str) -> None:
    """``what`` (the ``extra``'s package) is not importable here: skip with the reason, or fail
    in the environment made for it."""
    if extra in os.environ.get("CSP_EXTRAS_INSTALLED", "").split(","):
        pytest.fail(f"{what} is missing from .venv-{extra}, the environment made for it", pytrace=False)
    why = os.environ.get(f"CSP_{extra.upper()}_UNAVAILABLE", "")
    pytest.skip(
        why or f"needs {what}: `make test-{extra}` installs it in .venv-{extra} and runs this there",
        allow_module_level=True,
    )
