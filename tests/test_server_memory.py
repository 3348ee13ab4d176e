"""Memory a refused message frees goes back to the system (issue 23, finding 4)."""

import ctypes

import pytest

from csp_server import memory


def test_the_allocator_is_tuned_where_the_c_library_is_glibc():
    if memory._LIBC is None:
        pytest.skip("not glibc")
    assert memory.tune_allocator() is True


def test_large_refusals_trim_at_most_once_per_interval(monkeypatch):
    calls = []

    class FakeLibc:
        """glibc's malloc_trim(size_t) -> int: 1 if memory was released."""

        def malloc_trim(self, pad):
            assert isinstance(pad, int | ctypes.c_size_t)
            calls.append(pad)
            return 1

    monkeypatch.setattr(memory, "_LIBC", FakeLibc())
    monkeypatch.setattr(memory, "_last_trim", 0.0)
    assert memory.released_large(memory.TRIM_AFTER_BYTES - 1) is False  # small: nothing
    assert memory.released_large(24 << 20) is True
    started = [memory.released_large(24 << 20) for _ in range(100)]  # within the interval
    assert not any(started)
    monkeypatch.setattr(memory, "_last_trim", 0.0)  # the interval has passed
    assert memory.released_large(memory.TRIM_AFTER_BYTES) is True
