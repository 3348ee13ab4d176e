"""``--server URL`` -> a link (network libraries imported only for their scheme)."""

from __future__ import annotations

from collections.abc import Callable

from ..link import Link
from ..messages import PolicySpec
from .urls import parse_server_url

__all__ = ["open_link"]


def open_link(
    url: str,
    *,
    session_id: str = "robot0",
    token: str | None = None,
    image_encoding: str = "jpeg",
    jpeg_quality: int = 90,
    zenoh_mode: str = "pubsub",
    zenoh_config: str | None = None,
    zenoh_prefix: str = "csp",
    link_timeout_s: float = 1.0,
    fake_policy: Callable[[], tuple[Callable, PolicySpec]] | None = None,
    fake_compute_s: float = 0.0,
) -> Link:
    """Build (not open) the link for one ``url``.

    ``link_timeout_s`` is how long a network link may hear nothing from its server (its
    replies and its answers to the link's probes) before it reports itself down.
    ``fake://`` needs ``fake_policy``: a factory returning ``(policy_fn, spec)``, because
    what the fake serves depends on the robot (the CLI picks it).
    """
    u = parse_server_url(url)
    if u.scheme == "grpc":
        from .grpc_link import GrpcLink

        return GrpcLink(
            u.target,
            session_id=session_id,
            token=token,
            image_encoding=image_encoding,
            jpeg_quality=jpeg_quality,
            silence_s=link_timeout_s,
        )
    if u.scheme == "zenoh":
        from .zenoh_link import ZenohLink

        return ZenohLink(
            u.endpoint,
            robot_id=session_id,
            token=token,
            image_encoding=image_encoding,
            jpeg_quality=jpeg_quality,
            mode=zenoh_mode,
            prefix=zenoh_prefix,
            config_file=zenoh_config,
            silence_s=link_timeout_s,
        )
    if fake_policy is None:
        raise ValueError("fake:// needs an in-process policy")
    from .inprocess import InProcessLink

    policy, spec = fake_policy()
    return InProcessLink(policy, spec, compute_s=fake_compute_s)
