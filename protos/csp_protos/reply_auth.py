"""Authenticated Zenoh replies: the server tags every chunk it publishes, robots verify.

Why: on gRPC the channel is the server's, but on Zenoh any peer on the network can publish
to ``csp/<robot>/actions``. A token checked only by the server let an outsider inject
chunks that a robot executed. So with a token the server attaches
``HMAC-SHA256(reply_key(token), key_expr || 0x00 || payload)`` to every reply, and a client
executes nothing whose tag does not verify. The key expression is inside the MAC, so a
chunk for one robot cannot be replayed to another; replies also carry the request id, which
the client matches against its own pending requests, so an old chunk replayed later is
refused as unknown.

The token is still sent in the clear as the requests' attachment and nothing here encrypts
payloads: turn on Zenoh's TLS (``--zenoh-config``) for confidentiality.
"""

from __future__ import annotations

import hashlib
import hmac

__all__ = ["TAG_PREFIX", "reply_key", "sign_reply", "verify_reply"]

TAG_PREFIX = b"csp-hmac-sha256-v1:"
_KEY_LABEL = b"csp.v1 zenoh reply authentication"


def reply_key(token: str) -> bytes:
    """The MAC key derived from the shared token (never the token itself on the wire)."""
    return hmac.new(token.encode("utf-8"), _KEY_LABEL, hashlib.sha256).digest()


def sign_reply(key: bytes, key_expr: str, payload: bytes) -> bytes:
    """The attachment for one reply published on (or answered to) ``key_expr``."""
    mac = hmac.new(key, key_expr.encode("utf-8") + b"\x00" + payload, hashlib.sha256).digest()
    return TAG_PREFIX + mac


def verify_reply(key: bytes, key_expr: str, payload: bytes, attachment: bytes | None) -> bool:
    """True only for a reply tagged by a holder of the token for exactly this key and payload."""
    if not attachment or not attachment.startswith(TAG_PREFIX):
        return False
    return hmac.compare_digest(attachment, sign_reply(key, key_expr, payload))
