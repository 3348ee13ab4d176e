"""``csp-server --openpi-aliases FILE``: openpi clients' own observation keys, declared.

openpi's LIBERO and DROID examples send ``observation/image``, ``observation/wrist_image``,
``observation/state`` (DROID: ``observation/exterior_image_1_left``,
``observation/joint_position``, ...), and ``prompt``; a bundle names its inputs its own way
(``agentview_image``, ``robot0_joint_pos``). Without a table those clients were refused. The
table is a JSON object ``{"client key": "bundle key"}``, checked against the bundle when the
server starts::

    {"observation/image": "agentview_image",
     "observation/wrist_image": "robot0_eye_in_hand_image",
     "observation/state": "robot0_joint_pos"}

A target must be one of the bundle's observation keys (or ``prompt``); no two aliases may
name the same target; an alias may not itself be a bundle key (it would hide that key). A
request that sends both an alias and its target is refused naming both (never one silently
winning); keys in neither the table nor the bundle are still refused naming the key.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from csp_core.cli import UsageError
from csp_server.errors import ServeError

__all__ = ["MAX_ALIASES", "apply_aliases", "load_aliases"]

MAX_ALIASES = 256
PROMPT = "prompt"


def check_aliases(table: Any, bundle_keys: Iterable[str], where: str) -> dict[str, str]:
    """``table`` checked against the bundle's keys; a UsageError naming ``where`` otherwise."""
    keys = set(bundle_keys)
    if not isinstance(table, dict):
        raise UsageError(f'{where}: must be a JSON object {{"client key": "bundle key"}}')
    if len(table) > MAX_ALIASES:
        raise UsageError(f"{where}: {len(table)} aliases, at most {MAX_ALIASES}")
    targets: dict[str, str] = {}
    for alias, target in table.items():
        if not isinstance(target, str) or not target:
            raise UsageError(f"{where}: {alias!r} must map to a bundle key (a string)")
        if target not in keys and target != PROMPT:
            raise UsageError(
                f"{where}: {alias!r} -> {target!r}: not an observation key of the bundle"
                f" (its keys: {sorted(keys)}, or {PROMPT!r})"
            )
        if alias in keys or alias == PROMPT:
            raise UsageError(f"{where}: {alias!r} is itself a bundle key; it cannot be an alias")
        if target in targets:
            raise UsageError(
                f"{where}: {targets[target]!r} and {alias!r} both map onto {target!r}; a key can be"
                " mapped onto once"
            )
        targets[target] = alias
    return dict(table)


def load_aliases(path: str, bundle_keys: Iterable[str]) -> dict[str, str]:
    """The table in ``path`` (JSON), checked; a UsageError naming ``--openpi-aliases``."""
    where = f"--openpi-aliases {path}"
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise UsageError(f"{where}: {exc.strerror or exc}") from None
    try:
        table = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{where}: invalid JSON ({exc})") from None
    return check_aliases(table, bundle_keys, where)


def apply_aliases(obs: Mapping[Any, Any], aliases: Mapping[str, str]) -> dict[Any, Any]:
    """``obs`` with each alias renamed to its bundle key (a new dict; other keys untouched)."""
    if not aliases:
        return dict(obs)
    out: dict[Any, Any] = {}
    for key, value in obs.items():
        target = aliases.get(key, key) if isinstance(key, str) else key
        if target in out:
            other = next(
                k for k in obs if k != key and (aliases.get(k, k) if isinstance(k, str) else k) == target
            )
            raise ServeError("INVALID_ARGUMENT", f"given twice, as {other!r} and {key!r}", f"obs.{target}")
        out[target] = value
    return out
