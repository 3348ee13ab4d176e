"""``data_wait_share``: the fraction of the optimisation time spent waiting for a batch.

The trainer times each step with ``time.perf_counter``: the wait is the batch feed (for a
camera run with ``loader_workers=0``, the gather and random shift in-process), the step time
the feed plus forward, backward and optimiser step. Wall-clock shares would be a race on a
shared machine, so the trainer's clock is replaced by one that only moves when the test says:
the augmentation costs ``feed`` seconds of it per batch, the forward pass ``compute``. The
share must then be exactly ``feed / (feed + compute)``, in the result, the checkpoint and the
log, and it must move the right way when the loader is the slow side.
"""

from __future__ import annotations

import json
import time
import types

import pytest
from test_vision_data import write_camera_demos

from csp_training import data as train_data
from csp_training import trainer
from csp_training.checkpoint import read_checkpoint
from csp_training.data import obs_preset
from csp_training.trainer import TrainRequest, train


class _Clock:
    """A ``perf_counter`` that advances only by ``spend``; the rest of ``time`` is the real one."""

    def __init__(self) -> None:
        self.now = 1000.0

    def perf_counter(self) -> float:
        return self.now

    def spend(self, seconds: float) -> None:
        self.now += seconds


def _run(tmp_path, monkeypatch, *, feed: float, compute: float, images: bool = True):
    clock = _Clock()
    fake_time = types.SimpleNamespace(**{n: getattr(time, n) for n in dir(time) if not n.startswith("_")})
    fake_time.perf_counter = clock.perf_counter
    monkeypatch.setattr(trainer, "time", fake_time)

    real_shift = train_data.random_shift

    def slow_shift(*args, **kwargs):  # the loader's augmentation, in-process (workers=0)
        clock.spend(feed)
        return real_shift(*args, **kwargs)

    monkeypatch.setattr(train_data, "random_shift", slow_shift)
    real_forward = trainer._TrainStep.forward

    def slow_forward(self, *args, **kwargs):
        clock.spend(compute)
        return real_forward(self, *args, **kwargs)

    monkeypatch.setattr(trainer._TrainStep, "forward", slow_forward)
    cams = write_camera_demos(tmp_path)
    overrides = {"aug_shift": 2, "loader_workers": 0, "log_every": 2} if images else {"log_every": 2}
    req = TrainRequest(
        [str(cams)], "csp", 8, tmp_path / "ck", split=3, config="tiny", steps=4,
        obs_keys=obs_preset("vision" if images else "state"), language="learned", show_progress=False,
        overrides=overrides,
    )  # fmt: skip
    return train(req), tmp_path / "ck"


def _logged_shares(out):
    rows = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    return [r["data_wait_share"] for r in rows if "data_wait_share" in r]


def test_a_slow_loader_is_reported_as_a_high_share(tmp_path, monkeypatch):
    res, out = _run(tmp_path, monkeypatch, feed=3.0, compute=1.0)
    # two cameras per batch: two shifts of 3 s against one forward of 1 s
    assert res.data_wait_share == pytest.approx(6.0 / 7.0)
    assert _logged_shares(out) == pytest.approx([6.0 / 7.0, 6.0 / 7.0])
    assert read_checkpoint(out).info["data_wait_share"] == pytest.approx(6.0 / 7.0)


def test_a_fast_loader_is_reported_as_a_low_share(tmp_path, monkeypatch):
    res, out = _run(tmp_path, monkeypatch, feed=0.5, compute=9.0)
    assert res.data_wait_share == pytest.approx(1.0 / 10.0)
    assert _logged_shares(out) == pytest.approx([0.1, 0.1])


def test_batches_held_on_the_device_wait_for_nothing(tmp_path, monkeypatch):
    """A low-dim run indexes tensors already on the device: no loader, no augmentation."""
    res, out = _run(tmp_path, monkeypatch, feed=5.0, compute=1.0, images=False)
    assert res.data_wait_share == 0.0 and _logged_shares(out) == [0.0, 0.0]
