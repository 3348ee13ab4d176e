"""An unreachable server is named with its address, the reason and a hint, at once (issue 25).

Before: ``csp-client --server grpc://127.0.0.1:PORT`` with nothing listening waited its 15 s
``--connect-timeout`` in silence, then said ``DEADLINE_EXCEEDED: Deadline Exceeded``. The
addresses here are real loopback ports: one bound then closed (nothing listening: refused),
one listening that never speaks (accepts, never answers gRPC). Times are not asserted (the
figures are in /work/notes/cli25.md); the default 15 s timeout is left in place, so a test
that waited for it would be seen as a slow test, not a pass.
"""

from __future__ import annotations

import socket

import pytest

from csp_core import reach
from csp_core.reach import Endpoint, unreachable


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def silent_port():
    """Accepts connections (the kernel's backlog) and never sends a byte."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    yield s.getsockname()[1]
    s.close()


@pytest.mark.parametrize("scheme", ["grpc://127.0.0.1:{}", "zenoh://tcp/127.0.0.1:{}"])
def test_csp_client_names_a_closed_port_with_a_hint_and_exits_1(capsys, scheme):
    from csp_client.cli import main

    port = closed_port()
    assert main(["--robot", "mock", "--server", scheme.format(port)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(
        f"error: no csp-server answers at 127.0.0.1:{port} (connection refused); start one with"
    )
    assert "csp-server --bundle DIR" in err[0] and "--server " in err[0]
    assert ("zenoh://tcp/HOST:PORT" if scheme.startswith("zenoh") else "grpc://HOST:PORT") in err[0]


def test_a_failover_list_with_every_server_down_names_each(capsys):
    from csp_client.cli import main

    a, b = closed_port(), closed_port()
    assert main(["--robot", "mock", "--server", f"grpc://127.0.0.1:{a},grpc://127.0.0.1:{b}"]) == 1
    err = capsys.readouterr().err
    assert f"127.0.0.1:{a} (connection refused), 127.0.0.1:{b} (connection refused)" in err


def test_a_name_that_does_not_resolve_is_named(capsys):
    from csp_client.cli import main

    assert main(["--robot", "mock", "--server", "grpc://no-such-host.invalid:50051"]) == 1
    err = capsys.readouterr().err
    assert "no csp-server answers at no-such-host.invalid:50051 (cannot resolve" in err


def test_something_listening_that_never_answers_is_named_after_the_connect_timeout(capsys, silent_port):
    """The probe passes (a TCP accept); the transport's GetSpec then times out, and says what it means."""
    from csp_client.cli import main

    argv = ["--robot", "mock", "--server", f"grpc://127.0.0.1:{silent_port}", "--connect-timeout", "0.5"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "no answer to GetSpec within 0.5 s" in err and "--connect-timeout" in err
    assert "no csp-server answers" not in err


def test_csp_data_replay_names_a_closed_port(tmp_path, capsys):
    pytest.importorskip("grpc")
    from csp_data.cli import MCAP_MAGIC, main

    rec = tmp_path / "r.mcap"
    rec.write_bytes(MCAP_MAGIC)  # looks like a recording: the server is what is missing
    port = closed_port()
    assert main(["replay", str(rec), "--server", f"grpc://127.0.0.1:{port}"]) == 1
    err = capsys.readouterr().err
    assert f"error: no csp-server answers at 127.0.0.1:{port} (connection refused)" in err
    assert main(["replay", str(rec), "--server", "zenoh://tcp/127.0.0.1:1"]) == 2  # the URL, not the probe


# ------------------------------------------------------------------ csp_core.reach itself
def test_only_the_unreachable_endpoints_are_reported(silent_port):
    port = closed_port()
    ends = [Endpoint("up", "127.0.0.1", silent_port), Endpoint("down", "127.0.0.1", port)]
    assert unreachable(ends, within_s=0.3) == {"down": "connection refused"}
    assert unreachable([ends[0]], within_s=0.3) == {}


def test_a_refused_port_is_tried_again_until_the_window_ends(monkeypatch):
    """A server being restarted binds again: refused twice, then accepted, is reachable."""
    answers = iter(["connection refused", "connection refused", None])
    calls = []
    monkeypatch.setattr(reach, "probe", lambda host, port, timeout: calls.append(timeout) or next(answers))
    now = [0.0]
    clock = lambda: now[0]  # noqa: E731

    def sleep(s):
        now[0] += s

    assert unreachable([Endpoint("u", "h", 1)], within_s=1.0, clock=clock, sleep=sleep) == {}
    assert len(calls) == 3
    answers = iter(["connection refused"] * 100)
    calls.clear()
    now[0] = 0.0
    assert unreachable([Endpoint("u", "h", 1)], within_s=1.0, clock=clock, sleep=sleep) == {
        "u": "connection refused"
    }
    assert 5 <= len(calls) <= 11  # every RETRY_S within the window, and no more


def test_a_name_that_does_not_resolve_is_not_retried(monkeypatch):
    calls = []

    def probe(host, port, timeout):
        calls.append(host)
        return "cannot resolve 'x': Name or service not known"

    monkeypatch.setattr(reach, "probe", probe)
    assert "u" in unreachable([Endpoint("u", "x", 1)], within_s=1.0, sleep=lambda s: None)
    assert calls == ["x"]
