"""A peer on the Zenoh bus without the token: it sees everything, yet drives nothing.

Issue 23 finding 1: the client sent ``Bearer <token>`` with every request and the reply
key came from that token, so a listener signed its own chunks (8 of 8 executed in query
mode). Finding 3: token-less junk counted against the victim robot's window before the
token check (31 of 32 of its real observations refused). The attacks are those of
``bench/zenoh_attack.py`` (the figures in the README), run small: a sniffing peer on the
server's endpoint and behind a Zenoh router, in pub/sub and query mode, forging with every
key it can derive from what it captured, replaying requests and replies to the same and to
the other robot; and a token-less flood on the victim's key and on many robot ids.
"""

import sys
from pathlib import Path

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("onnxruntime")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import zenoh_attack
from support import FixtureConfig, build_bundle


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("attack")
    build_bundle(d, FixtureConfig(hidden=16))
    token = d / "token"
    token.write_text(zenoh_attack.TOKEN)
    return d, str(token)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["pubsub", "query", "router-pubsub", "router-query"])
def test_a_sniffing_peer_forges_and_replays_nothing_that_executes(setup, scenario):
    bundle, token = setup
    r = zenoh_attack.sniff(bundle, token, scenario, requests=12)
    # the attacker saw the traffic and tried: every request, and in pub/sub every reply
    assert r["captured_requests"] >= 12 and r["forgeries_sent"] > 0, r
    if scenario.endswith("pubsub"):
        assert r["captured_replies"] >= 12, r
    assert r["captures_with_token"] == 0, r  # no captured byte sequence holds the token
    assert r["illegit_executed"] == 0, r  # forged, replayed or cross-robot: none executed
    assert r["refused_unverified"] >= r["forgeries_sent"] // 2, r  # and the robots say so
    assert r["replayed_requests_served"] == 0 and r["replayed_queries_answered"] == 0, r
    assert r["genuine_executed"] >= 2 * 12 - 2, r  # the robots were served meanwhile


@pytest.mark.slow
@pytest.mark.parametrize("spread", [False, True], ids=["victim-key", "many-ids"])
def test_a_token_less_flood_takes_nothing_from_the_victim(setup, spread):
    bundle, token = setup
    r = zenoh_attack.flood(bundle, token, spread, requests=16)
    assert r["junk_samples"] > 2000, r
    assert r["victim_outcomes"] == {"chunk": 16}, r  # every real observation answered in 1 s
    assert r["junk_counted_unauthenticated"] > 0, r  # junk is counted, not answered
