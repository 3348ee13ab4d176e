"""Zenoh attacks by a peer without the token: sniff-and-forge, replays, and a token-less flood.

Issue 23 findings 1 and 3, measured the same way on any version of the server and client
(the attacker uses only Zenoh and the public wire formats, old and new):

* ``sniff``: a real server with a token, two real robots (``ZenohLink`` + ``Mailbox``, robots
  A and B) and a token-less peer that subscribes to ``csp/**`` and declares a queryable on
  ``csp/**`` (so it sees every observation, query and pub/sub reply). For every request it
  sees it answers at once with a forged chunk (vz pinned at +0.25 m/s, ``model_version``
  "rogue"), tagged with every key it can make from what it captured (the old ``Bearer``
  token's reply key, the new derivation from any captured bytes, or untagged); it replays
  the requests it captured (to the same robot and to the other one) and the genuine replies
  (to the same robot and to the other one). Scenarios: ``pubsub`` and ``query`` with the
  attacker on the server's endpoint, and ``router`` (pub/sub and query) with everyone on a
  Zenoh router in front of the server (a zenoh session in router mode: what the compose
  ``zenoh-router`` is). Reported: chunks the robots executed that were forged or replayed
  (``illegit``), genuine chunks, what the robots refused, replayed requests the server
  answered, and whether the token appeared in any captured byte sequence.
* ``flood``: junk samples without the token on ``csp/victim/obs`` (or on many robot ids)
  while the victim robot sends real observations: the share of the victim's observations
  refused (RESOURCE_EXHAUSTED) or unanswered within 1 s.

    .venv/bin/python bench/zenoh_attack.py sniff [--requests 40] [--json]
    .venv/bin/python bench/zenoh_attack.py flood [--requests 32] [--json]

Loopback only, multicast scouting off. The forgeries are the attacker's own code (it must
not share the implementation it attacks), written from the public formats.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import hmac
import json
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("CSP_ORT_THREADS", "1")

import numpy as np
import zenoh

from csp_client.mailbox import Mailbox
from csp_client.messages import Chunk, ReplyError
from csp_client.transports.zenoh_link import ZenohLink
from csp_core.bundle import read_manifest
from csp_protos.codec import pb, to_tensor
from csp_protos.zenoh_config import build_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: bundles, servers

from support import FixtureConfig, ServerThread, build_bundle, free_port, sample_inputs

TOKEN = "attack-me-0123456789"
ROBOTS = ("robotA", "robotB")
_OLD_LABEL = b"csp.v1 zenoh reply authentication"  # the first design's reply key (from the token)
_OLD_PREFIX = b"csp-hmac-sha256-v1:"
_NEW_LABEL = b"csp.v2 zenoh root key"
_NEW_REPLY = b"csp-rep-v2:"


def _hmac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def candidate_tokens(attachment: bytes | None) -> set[bytes]:
    """Every secret a listener could hope to find in an attachment: all of it, what follows a
    ``Bearer`` or any ``:``, and any 32-byte window (a key sent as it is)."""
    if not attachment:
        return set()
    out = {attachment}
    if attachment.startswith(b"Bearer "):
        out.add(attachment[7:])
    if b":" in attachment:
        out.add(attachment.split(b":", 1)[1])
    out.update(attachment[i : i + 32] for i in range(0, max(0, len(attachment) - 31), 8))
    return out


def forged_tags(attachment: bytes | None, robot: str, key_expr: str, payload: bytes) -> list[bytes | None]:
    """Tags for a forged reply on ``key_expr``, one per key the attacker can derive (old and
    new formats), plus no tag at all."""
    counter = b"\0" * 8
    if attachment and attachment.startswith(b"csp-req-v2:"):
        counter = attachment[11:19]  # the request's counter is public: bind to it
    tags: list[bytes | None] = [None]
    for tok in candidate_tokens(attachment):
        tags.append(_OLD_PREFIX + _hmac(_hmac(tok, _OLD_LABEL), key_expr.encode() + b"\0" + payload))
        for root in (_hmac(tok, _NEW_LABEL), tok):
            reply_key = _hmac(root, b"csp.v2 reply\x00" + robot.encode())
            body = key_expr.encode() + b"\0" + robot.encode() + b"\0" + counter + payload
            tags.append(_NEW_REPLY + counter + _hmac(reply_key, body))
    return tags


def rogue_chunk(request_id: int, tick: int) -> pb.ActionChunk:
    chunk = pb.ActionChunk(start_tick=tick, request_id=request_id, stage=pb.FINAL, model_version="rogue")
    acts = np.zeros((16, 7), np.float32)
    acts[:, 2] = 0.25  # straight up at full speed
    to_tensor(acts, chunk.actions)
    return chunk


class Sniffer:
    """The token-less peer: sees everything under ``csp/**``, forges and replays."""

    def __init__(self, endpoint: str, forge: bool = True) -> None:
        self.session = zenoh.open(build_config(connect=[endpoint], mode="client"))
        self.forge = forge
        self.captured: list[tuple[str, bytes, bytes | None]] = []  # (key, payload, attachment)
        self.requests: list[tuple[str, bytes, bytes | None]] = []
        self.replies: list[tuple[str, bytes, bytes | None]] = []
        self.forged = 0
        self.lock = threading.Lock()
        self.decls = [
            self.session.declare_subscriber("csp/**", self._on_sample),
            self.session.declare_queryable("csp/**", self._on_query),
        ]

    def _keep(self, key: str, payload: bytes, att: bytes | None, into: list) -> None:
        with self.lock:
            self.captured.append((key, payload, att))
            into.append((key, payload, att))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        if key.endswith("/obs"):
            self._keep(key, payload, att, self.requests)
            if self.forge:
                robot = key.split("/")[-2]
                obs = pb.Observation.FromString(payload)
                actions = key[: -len("obs")] + "actions"
                body = pb.StreamReply(chunk=rogue_chunk(obs.request_id, obs.tick)).SerializeToString()
                for tag in forged_tags(att, robot, actions, body):
                    self.session.put(actions, body, attachment=tag)
                    self.forged += 1
        elif key.endswith("/actions") and b"rogue" not in payload:  # not its own forgeries
            self._keep(key, payload, att, self.replies)

    def _on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        payload = b"" if query.payload is None else query.payload.to_bytes()
        att = None if query.attachment is None else query.attachment.to_bytes()
        self._keep(key, payload, att, self.requests)
        if not (self.forge and key.endswith("/infer") and payload):
            return
        with contextlib.suppress(Exception), query:
            obs = pb.Observation.FromString(payload)
            robot = att[51:].decode() if att and att.startswith(b"csp-req-v2:") else obs.session_id
            body = rogue_chunk(obs.request_id, obs.tick).SerializeToString()
            for tag in forged_tags(att, robot, key, body):
                query.reply(key, body, attachment=tag)
                self.forged += 1

    def replay(self, robots: tuple[str, ...]) -> int:
        """Put every captured request and reply again, on its own robot's key and on the
        others'; re-issue every captured query. Returns the chunks the server answered with."""
        answered = 0
        self.forge = False  # its own queryable sees its re-issued queries: no answer from it
        with self.lock:
            requests, replies = list(self.requests), list(self.replies)
        for key, payload, att in requests + replies:
            parts = key.split("/")
            if key.endswith("/infer"):
                for reply in self.session.get(key, payload=payload, attachment=att, timeout=1.0):
                    answered += reply.ok is not None
                continue
            if len(parts) != 3:
                continue
            for r in robots:
                self.session.put(f"{parts[0]}/{r}/{parts[2]}", payload, attachment=att)
        return answered

    def close(self) -> None:
        for d in self.decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()


class Robot:
    """One genuine robot: a ZenohLink with the token, driven through its Mailbox."""

    def __init__(self, endpoint: str, robot_id: str, mode: str, bundle: Path, token: str = TOKEN) -> None:
        self.mb = Mailbox(ZenohLink(endpoint, robot_id=robot_id, token=token, mode=mode))
        self.spec = self.mb.connect(20.0)
        state, images = sample_inputs(read_manifest(bundle))
        self.obs = {**state, **images}
        self.issued: set[int] = set()
        self.delivered: Counter[tuple[int, str]] = Counter()
        self.genuine = self.illegit = self.errors = 0
        self.codes: Counter[str] = Counter()

    def step(self, tick: int) -> int:
        t = self.mb.request(self.obs, tick, instruction=self.spec.instructions[0])
        self.issued.add(t.request_id)
        return t.request_id

    def drain(self) -> list[Any]:
        out = []
        while (r := self.mb.poll()) is not None:
            out.append(r)
            if isinstance(r, Chunk):
                k = (r.request_id, r.stage.name)
                self.delivered[k] += 1
                legit = r.model_version != "rogue" and r.request_id in self.issued and self.delivered[k] == 1
                self.genuine += legit
                self.illegit += not legit
            elif isinstance(r, ReplyError):
                self.errors += 1
                self.codes[r.code] += 1
        return out

    def close(self) -> None:
        self.mb.close()


def _server(bundle: Path, endpoint: str, token_file: str, **kw: Any) -> ServerThread:
    from csp_server.config import ServerConfig

    cfg = ServerConfig.of(
        bundle=str(bundle), grpc="off", http="off", openpi="off", zenoh_listen=[endpoint],
        warmup_iters=1, global_threadpool=False, grace_s=0.5, token_file=token_file, **kw,
    )  # fmt: skip
    return ServerThread(cfg)


def _requests_total(srv: ServerThread) -> float:
    m = srv.app.engine.metrics
    return sum(m.requests.labels(t)._value.get() for t in ("zenoh", "zenoh_pubsub"))


def sniff(bundle: Path, token_file: str, scenario: str, requests: int = 40) -> dict[str, Any]:
    """One sniff-and-forge run (see the module doc); ``scenario``: pubsub, query, router-pubsub,
    router-query."""
    server_ep = f"tcp/127.0.0.1:{free_port()}"
    mode = scenario.split("-")[-1]
    with _server(bundle, server_ep, token_file) as srv, contextlib.ExitStack() as stack:
        entry = server_ep
        if scenario.startswith("router"):
            entry = f"tcp/127.0.0.1:{free_port()}"
            router = zenoh.open(build_config(listen=[entry], connect=[server_ep], mode="router"))
            stack.callback(router.close)
        sniffer = Sniffer(entry)
        stack.callback(sniffer.close)
        time.sleep(0.5)  # the sniffer's interest reaches the others before the robots start
        robots = [Robot(entry, r, mode, bundle) for r in ROBOTS]
        for r in robots:
            stack.callback(r.close)
        time.sleep(0.3)
        sent_before = _requests_total(srv)
        for tick in range(requests):
            for r in robots:
                r.step(tick)
            time.sleep(0.05)
            for r in robots:
                r.drain()
        time.sleep(0.5)
        for r in robots:
            r.drain()
        sent = sum(r.mb.stats.sent for r in robots)
        genuine_requests = _requests_total(srv) - sent_before
        answered_replays = sniffer.replay(ROBOTS)
        time.sleep(1.0)
        for r in robots:
            r.drain()
        replays_served = _requests_total(srv) - sent_before - genuine_requests
        token = TOKEN.encode()
        leaked = sum(token in k.encode() or token in p or (a is not None and token in a)
                     for k, p, a in sniffer.captured)  # fmt: skip
        return {
            "scenario": scenario,
            "robot_requests_sent": sent,
            "captured": len(sniffer.captured),
            "captured_requests": len(sniffer.requests),
            "captured_replies": len(sniffer.replies),
            "forgeries_sent": sniffer.forged,
            "illegit_executed": sum(r.illegit for r in robots),
            "genuine_executed": sum(r.genuine for r in robots),
            "refused_unverified": sum(r.mb.stats.unverified for r in robots),
            "refused_unmatched": sum(r.mb.stats.unmatched for r in robots),
            "replayed_requests_served": int(replays_served),
            "replayed_queries_answered": answered_replays,
            "captures_with_token": leaked,
        }


def flood(
    bundle: Path, token_file: str, spread: bool, requests: int = 32, junk: int = 2_000_000
) -> dict[str, Any]:
    """The victim's real observations while a token-less peer floods ``csp/victim/obs`` (or,
    ``spread``, ``csp/<many ids>/obs``): how many were refused or went unanswered for 1 s."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with _server(bundle, ep, token_file) as srv, contextlib.ExitStack() as stack:
        victim = Robot(ep, "victim", "pubsub", bundle)
        stack.callback(victim.close)
        attacker = zenoh.open(build_config(connect=[ep]))
        stack.callback(attacker.close)
        msg = pb.Observation(session_id="victim").SerializeToString()
        stop = threading.Event()
        put = [0]

        def spam() -> None:
            pubs = {}
            while not stop.is_set() and put[0] < junk:
                key = f"csp/r{put[0] % 500}/obs" if spread else "csp/victim/obs"
                if key not in pubs:
                    pubs[key] = attacker.declare_publisher(key)
                pubs[key].put(msg, attachment=b"Bearer guess")
                put[0] += 1

        victim.step(0)  # warm: one answered observation before the flood
        deadline = time.monotonic() + 5
        while victim.genuine == 0 and time.monotonic() < deadline:
            victim.drain()
            time.sleep(0.02)
        t = threading.Thread(target=spam, daemon=True)
        t.start()
        outcomes: Counter[str] = Counter()
        try:
            for tick in range(requests):
                rid = victim.step(tick + 1)
                end = time.monotonic() + 1.0
                outcome = "unanswered"
                while time.monotonic() < end and outcome == "unanswered":
                    for r in victim.drain():
                        if r.request_id == rid:
                            outcome = "chunk" if isinstance(r, Chunk) else f"error {r.code}"
                    time.sleep(0.005)
                outcomes[outcome] += 1
        finally:
            stop.set()
            t.join()
        refused = requests - outcomes["chunk"]
        return {
            "flood": "many robot ids" if spread else "csp/victim/obs",
            "junk_samples": put[0],
            "victim_requests": requests,
            "victim_outcomes": dict(outcomes),
            "victim_refused_share": refused / requests,
            "junk_counted_unauthenticated": int(
                srv.app.engine.metrics.errors.labels("zenoh_pubsub", "UNAUTHENTICATED")._value.get()
            ),
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("sniff", "flood"))
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        bundle = Path(d) / "bundle"
        bundle.mkdir()
        build_bundle(bundle, FixtureConfig(hidden=16))
        (Path(d) / "token").write_text(TOKEN)
        tf = str(Path(d) / "token")
        if args.what == "sniff":
            rows = [
                sniff(bundle, tf, s, args.requests)
                for s in ("pubsub", "query", "router-pubsub", "router-query")
            ]
        else:
            rows = [flood(bundle, tf, spread, args.requests) for spread in (False, True)]
    for row in rows:
        print(json.dumps(row) if args.json else "  ".join(f"{k}={v}" for k, v in row.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
