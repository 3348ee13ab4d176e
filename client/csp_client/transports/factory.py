"""``--server URL`` -> a transport (network libraries imported only for their scheme)."""

from __future__ import annotations

from collections.abc import Callable

from ..messages import PolicySpec
from ..transport import PolicyTransport
from .urls import parse_server_url

__all__ = ["open_transport"]


def open_transport(
    url: str,
    *,
    session_id: str = "robot0",
    token: str | None = None,
    image_encoding: str = "jpeg",
    zenoh_mode: str = "pubsub",
    fake_policy: Callable[[], tuple[Callable, PolicySpec]] | None = None,
) -> PolicyTransport:
    """Build (not connect) the transport for ``url``.

    ``fake://`` needs ``fake_policy``: a factory returning ``(policy_fn, spec)``, because
    what the fake serves depends on the robot (the CLI picks it).
    """
    u = parse_server_url(url)
    if u.scheme == "grpc":
        from .grpc_transport import GrpcTransport

        return GrpcTransport(u.target, session_id=session_id, token=token, image_encoding=image_encoding)
    if u.scheme == "zenoh":
        from .zenoh_transport import ZenohTransport

        return ZenohTransport(
            u.endpoint, robot_id=session_id, token=token, image_encoding=image_encoding, mode=zenoh_mode
        )
    if fake_policy is None:
        raise ValueError("fake:// needs an in-process policy")
    from .inprocess import InProcessTransport

    policy, spec = fake_policy()
    return InProcessTransport(policy, spec, session_id=session_id)
