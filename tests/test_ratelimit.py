"""Rate-limited logging: a flood from outside costs one line per interval, with its count."""

import logging
import time

from csp_core.ratelimit import RateLimitedLog


def test_a_flood_is_one_line_per_interval_and_the_next_line_counts_it(caplog):
    log = RateLimitedLog(logging.getLogger("csp.test.ratelimit"), interval_s=0.2)
    with caplog.at_level(logging.WARNING, logger="csp.test.ratelimit"):
        logged = [log.warning("bad", "refused %s", i) for i in range(100)]
        assert logged.count(True) == 1 and caplog.messages == ["refused 0"]
        assert log.warning("other", "another kind")  # kinds are limited separately
        time.sleep(0.25)
        assert log.warning("bad", "refused %s", 100)
    assert caplog.messages[-1] == "refused 100 (and 99 more like it in the last 0.2 s)"
