"""``csp-client``'s settings from flags, ``CSP_CLIENT_*`` variables and a ``--config`` file.

Why: the server reads ``CSP_SERVER_<FLAG>`` and ``--config FILE`` (flags win, then the
environment, then the file, then the defaults); a robot's client is started by the same
people, often from a systemd unit or a container where a file or the environment is the
natural place for ``--server``, the token file and the safety limits. The scheme is the
server's, mirrored, and built on the same :mod:`csp_core.settings` layers:

* ``CSP_CLIENT_<NAME>``: ``NAME`` is the flag without ``--``, upper case, ``_`` for ``-``
  (``--max-lin-speed`` -> ``CSP_CLIENT_MAX_LIN_SPEED``, ``--token-file`` ->
  ``CSP_CLIENT_TOKEN_FILE``), in the flag's units (``CSP_CLIENT_WATCHDOG_MS=250``);
* ``--config FILE`` (JSON, or TOML for ``.toml``): an object whose keys are the same names
  (``max_lin_speed`` or ``max-lin-speed``), flat or nested by section (``{"safety":
  {"max_lin_speed": 0.1}}``); a key that is no setting is refused, naming it;
* every value goes through the flag's own conversion and checks, so a wrong type or an out
  of range value is a usage error naming the variable or the file key;
* ``--robot`` and ``--server`` are required from one of the three sources.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from csp_core import settings
from csp_core.cli import UsageError

from .options import ClientOptions

__all__ = ["ENV_PREFIX", "REQUIRED", "load_options"]

ENV_PREFIX = "CSP_CLIENT_"
#: Settings a run cannot do without (their dataclass defaults are for library users).
REQUIRED = ("robot", "server")


def load_options(
    args: argparse.Namespace | Mapping[str, Any], env: Mapping[str, str], config_file: str | None = None
) -> ClientOptions:
    """Defaults < file < environment < flags, checked across fields (a UsageError otherwise).

    ``args`` holds only the flags that were given (the parser's defaults are SUPPRESS);
    names in it that are not settings (``json``, ``config``, ``debug``) are ignored.
    """
    given = dict(vars(args)) if isinstance(args, argparse.Namespace) else dict(args)
    layers = [settings.env_layer(ClientOptions, env, ENV_PREFIX)]
    if config_file:
        layers.append(
            settings.file_layer(ClientOptions, settings.read_file(config_file), f"--config {config_file}")
        )
    for name in REQUIRED:
        if name not in given and not any(name in layer for layer in layers):
            raise UsageError(
                f"--{name} is required (or {ENV_PREFIX}{name.upper()}, or {name!r} in a --config file)"
            )
    opts = settings.from_args(ClientOptions, given, layers=layers)
    try:
        opts.validate()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return opts
