"""Free-text instructions: a bundle's sentence encoder, run without torch (docs/interfaces.md §4).

A policy trained on a frozen sentence encoder (all-MiniLM-L6-v2) conditions on the
encoder's embedding, not on an id, so it can be asked in words it never saw in training
("push the C key" for "press the C key"). For that the bundle ships the encoder itself:
``language/encoder.onnx`` (token ids and attention mask in, the pooled, L2-normalised
sentence embedding out: pooling and normalisation live inside the graph, so this module
does not re-implement them) and ``language/tokenizer.json`` (read with the ``tokenizers``
library). :class:`TextEncoder` turns one string into that ``(D,)`` vector.

What it guarantees, because the text comes from the network:

* bounded work: a text is refused above :data:`MAX_TEXT_CHARS` characters, and tokens are
  truncated at the model's ``max_tokens`` (what sentence-transformers does);
* bounded memory: results are kept in an LRU cache of ``cache_size`` entries, keyed by the
  normalised text (the one rule of :meth:`csp_core.contract.InstructionTable.normalize`, so
  "Push the C key." and "push the c key" are one entry and one embedding);
* a finite unit vector, or :class:`csp_core.contract.InstructionError`: never a NaN row fed
  to a policy.

Known instructions never come here: :class:`~csp_core.contract.InstructionTable` answers
them from the bundle's table rows, bit-identical to a bundle without an encoder.

Importing this module imports neither onnxruntime nor ``tokenizers``; constructing an
encoder imports ``tokenizers`` (the ``server`` extra), :meth:`TextEncoder.open` onnxruntime.
"""

from __future__ import annotations

import math
import os
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from csp_core.bundle import BundleError
from csp_core.contract import InstructionError, InstructionTable

__all__ = [
    "ENCODER_INPUTS",
    "ENCODER_OUTPUT",
    "MAX_TEXT_CHARS",
    "TextEncoder",
    "TextEncoderError",
]

#: Graph inputs, both int64 ``(B, T)``: token ids and the attention mask (1 = real token).
ENCODER_INPUTS = ("input_ids", "attention_mask")
#: Graph output: float32 ``(B, D)``, mean-pooled over real tokens and L2-normalised.
ENCODER_OUTPUT = "sentence_embedding"
#: Longest text accepted (characters). The server already refuses instructions over 1024
#: bytes; this bounds a library caller's tokenizer work the same way.
MAX_TEXT_CHARS = 4096
#: How far from norm 1 an output may be before it is refused (the graph normalises; a
#: vector off by more than this is degenerate, e.g. all-zero from an empty token set).
_UNIT_TOL = 1e-3


class TextEncoderError(BundleError):
    """The encoder files are missing, malformed, or disagree with the bundle (a bad bundle)."""


class TextEncoder:
    """One string -> the bundle encoder's ``(D,)`` float32 unit embedding, cached.

    ``encoder_path`` is the ONNX graph, ``tokenizer_path`` the ``tokenizers`` JSON;
    ``max_tokens`` truncates longer token sequences; ``dim`` (when given) is checked against
    the graph's output. The tokenizer is read here (cheap, and it validates the file); the
    onnxruntime session is opened by :meth:`open`, or at the first :meth:`encode`.
    Thread-safe: the server may embed from several threads.
    """

    def __init__(
        self,
        encoder_path: str | os.PathLike[str],
        tokenizer_path: str | os.PathLike[str],
        *,
        max_tokens: int,
        dim: int | None = None,
        cache_size: int = 1024,
        threads: int = 0,
    ) -> None:
        from tokenizers import Tokenizer

        if max_tokens < 1:
            raise TextEncoderError(f"max_tokens must be >= 1, got {max_tokens}")
        if cache_size < 0:
            raise ValueError(f"cache_size must be >= 0, got {cache_size}")
        self.encoder_path = Path(encoder_path)
        self.tokenizer_path = Path(tokenizer_path)
        if not self.encoder_path.is_file():
            raise TextEncoderError(f"{self.encoder_path}: encoder graph missing")
        try:
            tok = Tokenizer.from_file(str(self.tokenizer_path))
        except Exception as exc:  # the library raises plain Exception on a bad file
            raise TextEncoderError(f"{self.tokenizer_path}: not a readable tokenizer ({exc})") from None
        # One sequence per call, no padding to a fixed width (the graph takes any T), and
        # the model's own length limit; whatever the exported JSON said about either.
        tok.no_padding()
        tok.enable_truncation(max_length=max_tokens)
        self._tokenizer = tok
        self.max_tokens = int(max_tokens)
        self.dim = dim
        self.cache_size = int(cache_size)
        self._threads = threads
        self._session: Any = None
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    # -- session --------------------------------------------------------------------------
    def open(self) -> None:
        """Open the onnxruntime session and check the graph's I/O (idempotent)."""
        with self._lock:
            if self._session is not None:
                return
            from csp_core.onnx_sessions import open_session

            try:
                session = open_session(self.encoder_path, intra_op_threads=self._threads)
            except Exception as exc:
                raise TextEncoderError(f"{self.encoder_path}: not a loadable ONNX graph ({exc})") from None
            ins = [i.name for i in session.get_inputs()]
            outs = session.get_outputs()
            if set(ins) != set(ENCODER_INPUTS) or ENCODER_OUTPUT not in [o.name for o in outs]:
                raise TextEncoderError(
                    f"{self.encoder_path}: encoder graph has inputs {ins} / outputs {[o.name for o in outs]};"
                    f" expected {list(ENCODER_INPUTS)} / [{ENCODER_OUTPUT!r}]"
                )
            shape = next(o.shape for o in outs if o.name == ENCODER_OUTPUT)
            width = shape[-1] if shape else None
            if self.dim is not None and isinstance(width, int) and width != self.dim:
                raise TextEncoderError(
                    f"{self.encoder_path}: encoder gives {width}-D embeddings, the bundle's language is"
                    f" {self.dim}-D"
                )
            self._session = session

    def close(self) -> None:
        with self._lock:
            self._session = None

    # -- embedding ------------------------------------------------------------------------
    def tokenize(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """``(input_ids, attention_mask)``, int64 ``(1, T)`` with ``T <= max_tokens``."""
        enc = self._tokenizer.encode(text)
        ids = np.asarray([enc.ids], dtype=np.int64)
        mask = np.asarray([enc.attention_mask], dtype=np.int64)
        return ids, mask

    def encode_uncached(self, text: str) -> np.ndarray:
        """The embedding of ``text`` exactly as given (no normalisation, no cache).

        The export's parity check uses this on the training texts; serving goes through
        :meth:`encode`.
        """
        if len(text) > MAX_TEXT_CHARS:
            raise InstructionError(
                f"instruction of {len(text)} characters exceeds the limit of {MAX_TEXT_CHARS}"
            )
        if self._session is None:
            self.open()
        ids, mask = self.tokenize(text)
        if ids.shape[1] == 0 or not mask.any():
            raise InstructionError(f"instruction {text[:200]!r} has no tokens the policy's encoder can read")
        (out,) = self._session.run([ENCODER_OUTPUT], {"input_ids": ids, "attention_mask": mask})
        vec = np.asarray(out, dtype=np.float32).reshape(-1)
        norm = float(np.linalg.norm(vec)) if np.isfinite(vec).all() else math.nan
        if not abs(norm - 1.0) <= _UNIT_TOL:
            raise InstructionError(
                f"instruction {text[:200]!r} gave a degenerate embedding (norm {norm:.3g})"
            )
        if self.dim is not None and vec.shape[0] != self.dim:
            raise TextEncoderError(
                f"encoder gave a {vec.shape[0]}-D embedding, the bundle's language is {self.dim}-D"
            )
        return vec

    def encode(self, text: str) -> np.ndarray:
        """The ``(D,)`` embedding of ``text`` after the instruction rule; read-only, cached.

        The same normalised text returns the same array object while it is cached, so a
        robot that sends one instruction every tick costs one encoder run.
        """
        if len(text) > MAX_TEXT_CHARS:  # before normalising: bound the work on the raw text
            raise InstructionError(
                f"instruction of {len(text)} characters exceeds the limit of {MAX_TEXT_CHARS}"
            )
        key = InstructionTable.normalize(text)
        if not key:
            raise InstructionError("instruction is empty (only whitespace and full stops)")
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                self.hits += 1
                return hit
        vec = self.encode_uncached(key)
        vec.setflags(write=False)
        with self._lock:
            self.misses += 1
            if self.cache_size:
                vec = self._cache.setdefault(key, vec)  # a concurrent miss keeps one array
                self._cache.move_to_end(key)
                while len(self._cache) > self.cache_size:
                    self._cache.popitem(last=False)
        return vec

    __call__ = encode

    def cached(self, text: str) -> bool:
        """Whether ``encode(text)`` would be a cache hit (no encoder run). Touches nothing, so a
        caller can budget the misses (the server limits new texts per second) before paying one."""
        if len(text) > MAX_TEXT_CHARS:
            return False
        key = InstructionTable.normalize(text)
        with self._lock:
            return key in self._cache

    def __len__(self) -> int:
        """Entries in the cache."""
        return len(self._cache)
