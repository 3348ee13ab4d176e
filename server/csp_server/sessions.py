"""Per-session state (last instruction, last tick) and the active-session estimate.

Memory is bounded by construction, because session ids and instructions come from the
network: a request is validated (id length, instruction length, a tick >= 0, an instruction the policy
knows or, for a free-text bundle, one its sentence encoder embeds; those embeddings are
cached and bounded by the encoder) before any state is created for it, and at most
``max_sessions`` sessions are kept, least recently used evicted first. A flood of distinct
or oversized ids therefore costs a bounded amount.

CPU is bounded too: for a free-text bundle every instruction the encoder has not embedded yet
costs one sentence-encoder run (~10 ms of a CPU core, on the request path), so a client cycling
through fresh strings could take the server's time from every robot. At most ``new_text_per_s``
such embeddings run per second (a token bucket holding one second's worth); past it a new text
is RESOURCE_EXHAUSTED on ``instruction``, to be retried, while known and cached instructions,
and every session's current one, go on unaffected.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from csp_core.contract import InstructionError, InstructionTable
from csp_server.errors import ServeError

__all__ = ["MAX_INSTRUCTION_BYTES", "MAX_SESSION_ID_BYTES", "SessionState", "Sessions"]

MAX_SESSION_ID_BYTES = 128
MAX_INSTRUCTION_BYTES = 1024


@dataclass
class SessionState:
    session_id: str
    instruction: str = ""
    lang: np.ndarray | None = None
    last_tick: int = -1
    last_seen: float = 0.0
    requests: int = 0


def _check_length(value: str, limit: int, field: str) -> None:
    # len() first: a multi-megabyte id is refused without encoding it
    if len(value) > limit or len(value.encode("utf-8", "replace")) > limit:
        n = len(value.encode("utf-8", "replace"))
        raise ServeError("INVALID_ARGUMENT", f"{n} bytes exceeds the limit of {limit}", field)


class Sessions:
    """Sessions by id, least recently used first; see the module doc for the bounds."""

    def __init__(
        self,
        language: InstructionTable,
        window_s: float = 2.0,
        max_sessions: int = 10000,
        new_text_per_s: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_sessions < 1:
            raise ValueError("max_sessions must be >= 1")
        if new_text_per_s < 0:
            raise ValueError("new_text_per_s must be >= 0 (0: no limit)")
        self.language = language
        self.new_text_per_s = float(new_text_per_s)
        self._clock = clock
        self._burst = max(1.0, self.new_text_per_s)  # the bucket holds one second's worth
        self._tokens = self._burst
        self._refilled = clock()
        self._bucket_lock = threading.Lock()
        self.new_text_refused = 0
        self.window_s = window_s
        self.max_sessions = max_sessions
        self._states: OrderedDict[str, SessionState] = OrderedDict()  # least recently used first
        self._active = 0
        self._active_at = 0.0
        self.evicted = 0
        #: Called once per evicted session (the server counts ``csp_sessions_evicted_total``).
        self.on_evict: Callable[[], None] | None = None

    def __len__(self) -> int:
        return len(self._states)

    def touch(self, session_id: str, instruction: str, tick: int) -> tuple[SessionState, np.ndarray]:
        """Record one request; returns the state and the embedding it should use.

        An empty instruction means "the session's last one" (or the policy's only one), so a
        client can send the text once instead of every tick. Nothing is stored for a request
        that is refused.
        """
        _check_length(session_id, MAX_SESSION_ID_BYTES, "session_id")
        _check_length(instruction, MAX_INSTRUCTION_BYTES, "instruction")
        if tick < 0:
            # the answering chunk starts at this tick; clients count from 0, so a negative one
            # is a corrupt or hostile message, refused rather than echoed as a chunk's start
            raise ServeError("INVALID_ARGUMENT", f"{tick} is negative; ticks count from 0", "tick")
        now = self._clock()
        st = self._states.get(session_id)
        try:
            if instruction:
                if st is not None and st.lang is not None and instruction == st.instruction:
                    lang = st.lang
                else:
                    self._budget_new_text(instruction, now)
                    lang = self.language.embed(instruction)
            elif st is not None and st.lang is not None:
                lang = st.lang
            else:
                lang = self.language.embed(None)
                instruction = self.language.instructions[0]
        except InstructionError as exc:
            raise ServeError("INVALID_ARGUMENT", exc.detail, exc.field) from None
        if st is None:
            while len(self._states) >= self.max_sessions:
                self._states.popitem(last=False)
                self.evicted += 1
                if self.on_evict is not None:
                    self.on_evict()
            st = SessionState(session_id)
            self._states[session_id] = st
        else:
            self._states.move_to_end(session_id)
        if instruction:
            st.instruction = instruction
        st.lang = lang
        st.last_tick = tick
        st.last_seen = now
        st.requests += 1
        return st, lang

    def would_embed(self, session_id: str, instruction: str) -> bool:
        """True when :meth:`touch` would run the sentence encoder for this request: a free-text
        bundle, and a text that is neither the session's current one, a table instruction nor
        cached. (Oversized texts or ids are False: touch refuses them before anything runs.)"""
        if not instruction or self.language.encoder is None:
            return False
        if len(instruction) > MAX_INSTRUCTION_BYTES or len(session_id) > MAX_SESSION_ID_BYTES:
            return False
        st = self._states.get(session_id)
        if st is not None and st.lang is not None and st.instruction == instruction:
            return False
        return self._needs_encoder(instruction)

    def _needs_encoder(self, instruction: str) -> bool:
        enc = self.language.encoder
        if enc is None or self.language.known(instruction) is not None:
            return False
        cached = getattr(enc, "cached", None)
        return not (cached is not None and cached(instruction))

    def take_new_text_token(self) -> None:
        """One sentence-encoder run from the budget; RESOURCE_EXHAUSTED (``instruction``) when spent."""
        if self.new_text_per_s:
            self._take_token(self._clock())

    def _budget_new_text(self, instruction: str, now: float) -> None:
        """Take a token when ``instruction`` would run the sentence encoder; refuse when none is left."""
        if self.new_text_per_s and self._needs_encoder(instruction):
            self._take_token(now)

    def _take_token(self, now: float) -> None:
        with self._bucket_lock:
            self._tokens = min(self._burst, self._tokens + (now - self._refilled) * self.new_text_per_s)
            self._refilled = now
            if self._tokens < 1.0:
                self.new_text_refused += 1
                raise ServeError(
                    "RESOURCE_EXHAUSTED",
                    f"more than {self.new_text_per_s:g} new instructions per second to embed; retry later",
                    "instruction",
                )
            self._tokens -= 1.0

    def recent(self, window_s: float) -> int:
        """Distinct sessions with a request in the last ``window_s``: how many requests a batch
        can expect soon. O(result), newest first, so it is cheap on the hot path."""
        return max(1, self._seen_since(self._clock() - window_s))

    def _seen_since(self, cutoff: float) -> int:
        n = 0
        for st in reversed(self._states.values()):
            if st.last_seen < cutoff:
                break
            n += 1
        return n

    def forget(self, session_id: str) -> None:
        self._states.pop(session_id, None)

    def active(self) -> int:
        """Sessions seen within the window (recomputed at most every 50 ms: it is on the hot
        path); the LRU order lets it stop at the first stale session."""
        now = self._clock()
        if now - self._active_at > 0.05:
            self._active = self._seen_since(now - self.window_s)
            self._active_at = now
        return self._active

    def get(self, session_id: str) -> SessionState | None:
        return self._states.get(session_id)
