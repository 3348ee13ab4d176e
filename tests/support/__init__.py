"""Test support shared by the tests and the benchmarks: synthetic bundles, a server thread.

Importable as ``support`` from tests (pytest puts ``tests/`` on ``sys.path``) and from the
benchmarks, which add ``tests/`` themselves.
"""

from support.bundles import FixtureConfig, build_bundle, sample_inputs
from support.servers import ServerThread, free_port, loopback_config

__all__ = ["FixtureConfig", "ServerThread", "build_bundle", "free_port", "loopback_config", "sample_inputs"]
