"""Zenoh key expressions of the ``csp.v1`` protocol: defined once, next to the proto.

``<prefix>`` is ``csp`` unless a deployment chooses another (``--zenoh-prefix``); one robot
id is one key-expression chunk and doubles as the server's session id.

* ``<prefix>/infer``: queryable, payload ``Observation``, replies ``ActionChunk`` (COARSE
  then FINAL on the same key: query with consolidation NONE to see both);
* ``<prefix>/spec``: queryable, replies ``PolicySpec``;
* ``<prefix>/<robot_id>/obs``: robots publish ``Observation``;
* ``<prefix>/<robot_id>/actions``: the server publishes ``StreamReply`` for that robot.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_PREFIX", "ZenohKeys", "check_robot_id"]

DEFAULT_PREFIX = "csp"
_FORBIDDEN = set("/*$?#")


def check_robot_id(robot_id: str) -> str:
    """A robot id must be one non-empty key-expression chunk (no ``/``, wildcards or ``$``)."""
    if not robot_id or _FORBIDDEN & set(robot_id) or robot_id.strip() != robot_id:
        raise ValueError(f"robot id {robot_id!r} must be a single key-expression chunk (no / * $ ? #)")
    return robot_id


@dataclass(frozen=True)
class ZenohKeys:
    """Every key expression under one prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        p = self.prefix.strip("/")
        if not p or any(not part or _FORBIDDEN & set(part) for part in p.split("/")):
            raise ValueError(f"zenoh prefix {self.prefix!r} must be one or more plain key chunks")
        object.__setattr__(self, "prefix", p)

    @property
    def infer(self) -> str:
        return f"{self.prefix}/infer"

    @property
    def spec(self) -> str:
        return f"{self.prefix}/spec"

    @property
    def all_obs(self) -> str:
        """What the server subscribes to: every robot's observations."""
        return f"{self.prefix}/*/obs"

    def obs(self, robot_id: str) -> str:
        return f"{self.prefix}/{check_robot_id(robot_id)}/obs"

    def actions(self, robot_id: str) -> str:
        return f"{self.prefix}/{check_robot_id(robot_id)}/actions"

    def robot_of(self, key_expr: str) -> str | None:
        """The robot id of an ``<prefix>/<robot_id>/obs`` key, or None for any other key."""
        parts = str(key_expr).split("/")
        n = len(self.prefix.split("/"))
        if len(parts) != n + 2 or "/".join(parts[:n]) != self.prefix or parts[-1] != "obs":
            return None
        return parts[n]
