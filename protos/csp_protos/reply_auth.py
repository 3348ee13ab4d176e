"""Authenticated Zenoh requests and replies, without the token ever crossing the bus.

Why: on Zenoh every peer on the network (or behind the same router) can read every sample
and query, and publish on any key. The first design sent ``Bearer <token>`` as each
request's attachment and keyed the reply tags from that token, so a listener learned the
token from one observation and signed its own chunks (8 of 8 executed in query mode).

Now the token is only the root of keys that never leave the two ends:

* ``root_key(token)``: HMAC-SHA256(token, label); each robot's keys come from it and the
  robot's public id (:func:`robot_keys`), one to sign requests and another to sign replies,
  so a reply can never pass as a request or the other way round, nor one robot's as
  another's;
* a request (an observation, a query, a spec probe) carries the attachment
  ``REQUEST_PREFIX || counter (8 bytes, big-endian) || HMAC-SHA256(request key, key_expr ||
  robot || counter || payload) || robot id``: the counter is the robot's own, increasing for
  every request (it starts at the wall clock in ns, so a restarted robot continues above its
  last run); the server checks the tag (constant-time) and then the counter against a
  sliding window per robot (:class:`ReplayWindow`), so a recorded request replayed later, or
  on another robot's key, is dropped;
* every reply carries ``REPLY_PREFIX || counter || HMAC-SHA256(reply key, key_expr ||
  robot || counter || payload)``, the counter being that of the request it answers: a
  robot executes a reply only for a request it sent (and whose request id it names), so a
  reply recorded for robot A does not verify for B nor for A's next request.

What a peer that sees everything can still do: read observations and chunks (nothing here
encrypts; Zenoh TLS through ``--zenoh-config`` does) and, right after a server restart, when
the windows are empty, make the server answer a recorded request once; that answer is bound
to a request the robot no longer has pending, so it moves nothing.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

__all__ = [
    "REPLY_PREFIX",
    "REQUEST_PREFIX",
    "ReplayWindow",
    "RequestCounter",
    "RobotKeys",
    "SignedRequest",
    "parse_request",
    "reply_counter",
    "robot_keys",
    "root_key",
    "sign_reply",
    "sign_request",
    "verify_reply",
    "verify_request",
]

REQUEST_PREFIX = b"csp-req-v2:"
REPLY_PREFIX = b"csp-rep-v2:"
_COUNTER = struct.Struct(">Q")
_MAC = hashlib.sha256().digest_size
_ROOT_LABEL = b"csp.v2 zenoh root key"
_MAX_ROBOT = 256  # bytes: longer ids are not parsed (the server's session ids are <= 128)


def root_key(token: str) -> bytes:
    """The key every robot key is derived from; never sent, like the token itself."""
    return hmac.new(token.encode("utf-8"), _ROOT_LABEL, hashlib.sha256).digest()


@dataclass(frozen=True)
class RobotKeys:
    """One robot's two keys: requests are signed with ``request``, replies with ``reply``."""

    robot: str
    request: bytes
    reply: bytes


def robot_keys(root: bytes, robot: str) -> RobotKeys:
    """The keys of ``robot`` (its public id), derived from the root key (HKDF-expand style)."""
    rid = robot.encode("utf-8")
    return RobotKeys(
        robot,
        hmac.new(root, b"csp.v2 request\x00" + rid, hashlib.sha256).digest(),
        hmac.new(root, b"csp.v2 reply\x00" + rid, hashlib.sha256).digest(),
    )


def _mac(key: bytes, key_expr: str, robot: str, counter: int, payload: bytes) -> bytes:
    # lengths are fixed or 0x00-terminated (neither key expressions nor robot ids hold 0x00),
    # so no two (key_expr, robot) pairs give the same bytes; the payload is hashed in place
    h = hmac.new(key, key_expr.encode("utf-8") + b"\x00" + robot.encode("utf-8") + b"\x00", hashlib.sha256)
    h.update(_COUNTER.pack(counter))
    h.update(payload)
    return h.digest()


class RequestCounter:
    """A robot's request counters: increasing, thread-safe, above any earlier run's."""

    def __init__(self, start: int | None = None) -> None:
        self._next = itertools.count(time.time_ns() if start is None else start)  # next(): atomic

    def __call__(self) -> int:
        return next(self._next)


def sign_request(keys: RobotKeys, key_expr: str, counter: int, payload: bytes) -> bytes:
    """The attachment of one request on ``key_expr`` (observation, query or spec probe)."""
    mac = _mac(keys.request, key_expr, keys.robot, counter, payload)
    return REQUEST_PREFIX + _COUNTER.pack(counter) + mac + keys.robot.encode("utf-8")


@dataclass(frozen=True)
class SignedRequest:
    """What a request's attachment says (not yet verified): who, which counter, the tag."""

    robot: str
    counter: int
    mac: bytes


def parse_request(attachment: bytes | None) -> SignedRequest | None:
    """The request's claims, or None if the attachment is not a request tag at all."""
    head = len(REQUEST_PREFIX) + _COUNTER.size + _MAC
    if not attachment or len(attachment) <= head or len(attachment) > head + _MAX_ROBOT:
        return None
    if not attachment.startswith(REQUEST_PREFIX):
        return None
    (counter,) = _COUNTER.unpack_from(attachment, len(REQUEST_PREFIX))
    try:
        robot = attachment[head:].decode("utf-8")
    except UnicodeDecodeError:
        return None
    return SignedRequest(robot, counter, attachment[head - _MAC : head])


def verify_request(keys: RobotKeys, key_expr: str, payload: bytes, request: SignedRequest) -> bool:
    """True only if a holder of the token signed exactly this request of ``keys.robot``."""
    if request.robot != keys.robot:
        return False
    return hmac.compare_digest(
        request.mac, _mac(keys.request, key_expr, keys.robot, request.counter, payload)
    )


def sign_reply(keys: RobotKeys, key_expr: str, counter: int, payload: bytes) -> bytes:
    """The attachment of a reply on ``key_expr`` to the request with ``counter``."""
    return REPLY_PREFIX + _COUNTER.pack(counter) + _mac(keys.reply, key_expr, keys.robot, counter, payload)


def reply_counter(attachment: bytes | None) -> int | None:
    """The request counter a reply says it answers (not yet verified), or None."""
    if not attachment or len(attachment) != len(REPLY_PREFIX) + _COUNTER.size + _MAC:
        return None
    if not attachment.startswith(REPLY_PREFIX):
        return None
    return int(_COUNTER.unpack_from(attachment, len(REPLY_PREFIX))[0])


def verify_reply(
    keys: RobotKeys, key_expr: str, counter: int, payload: bytes, attachment: bytes | None
) -> bool:
    """True only for a reply tagged by the server for this robot, key, request and payload."""
    if not attachment or reply_counter(attachment) != counter:
        return False
    return hmac.compare_digest(attachment, sign_reply(keys, key_expr, counter, payload))


class ReplayWindow:
    """Which request counters each robot has used: a counter is accepted once.

    A sliding window per robot (as IPsec's anti-replay, RFC 4303 §3.4.3): the highest
    counter seen and a bitmap of the ``width`` below it, so requests reordered on the way
    (a probe overtaking an observation) still pass, a repeat or anything older than the
    window does not. Only verified requests reach it, so junk cannot evict a robot; past
    ``robots`` the least recently seen robot is forgotten. Thread-safe (Zenoh threads).
    """

    def __init__(self, width: int = 1024, robots: int = 4096) -> None:
        self.width = width
        self.robots = robots
        self._mask = (1 << width) - 1
        self._seen: OrderedDict[str, tuple[int, int]] = OrderedDict()  # robot -> (top, bitmap)
        self._lock = threading.Lock()

    def accept(self, robot: str, counter: int) -> bool:
        """Record ``counter`` for ``robot``; False if it was used or is older than the window."""
        with self._lock:
            state = self._seen.get(robot)
            if state is None:
                top, bits = counter, 1
                self._seen[robot] = (top, bits)
                if len(self._seen) > self.robots:
                    self._seen.popitem(last=False)
                return True
            self._seen.move_to_end(robot)
            top, bits = state
            if counter > top:
                shift = counter - top
                bits = ((bits << shift) | 1) & self._mask if shift < self.width else 1
                self._seen[robot] = (counter, bits)
                return True
            age = top - counter
            if age >= self.width or (bits >> age) & 1:
                return False
            self._seen[robot] = (top, bits | (1 << age))
            return True
