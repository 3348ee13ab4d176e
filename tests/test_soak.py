"""A 60-second soak (bench/soak.py): 16 robots over gRPC, Zenoh and openpi at 20 Hz, 1% malformed
requests, one server restart. Nothing lost or mismatched, refusals only for malformed requests,
the server's counters agree with the clients', and memory stays flat."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

pytest.importorskip("zenoh")
pytest.importorskip("websockets")
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect.. must be used as a context manager:DeprecationWarning"
)


@pytest.mark.slow
def test_sixty_second_soak_with_a_restart():
    import soak

    report = soak.run_soak(60.0, clients=16, restart_every=30.0, window=15.0)
    assert report["wrong_count"] == 0, report["wrong"]
    assert report["restarts"] == 1 and len(report["rss_mb"]) == 2
    for name, t in report["transports"].items():
        assert t["answered"] > 0.8 * t["sent"], (name, t)  # 20 Hz kept up, apart from the restart
        assert t["refused"] > 0, (name, t)  # the 1% malformed requests were refused, not answered
        # what the server counted is what the clients saw, give or take requests lost in the restart
        assert abs(t["server_minus_clients"]) <= t["link_errors"], (name, t)
    for inc in report["rss_mb"]:
        assert inc["growth"] < 20.0, report["rss_mb"]
    assert report["ready_after_restart_s"][0] < 10.0
    print(report["first_window"], report["last_window"])
