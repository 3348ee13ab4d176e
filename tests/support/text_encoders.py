"""A tiny synthetic sentence encoder in a bundle's ``language/`` layout, for tests.

Why: the real one (all-MiniLM-L6-v2, the ``lang`` extra) is about 250 MB of dependencies and
not in ``make test``; the free-text path must still be tested. This writes the same two
files a MiniLM export writes, with the same I/O contract (:mod:`csp_core.text_encoder`):

* ``tokenizer.json``: a ``tokenizers`` WordLevel tokenizer built in code (lower-casing
  normaliser, whitespace/punctuation pre-tokenizer, ``[CLS] $A [SEP]`` like BERT, so every
  text has at least two tokens; unknown words become ``[UNK]``);
* ``encoder.onnx``: an embedding lookup, mean pooling over the attention mask and L2
  normalisation, built with ``onnx.helper`` (no torch needed).

:func:`reference_embedding` computes the same vector in numpy, so a test can check what the
served embedding should be without trusting the code under test.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csp_core.text_encoder import ENCODER_INPUTS, ENCODER_OUTPUT

__all__ = ["SPECIALS", "TinyEncoder", "build_text_encoder", "reference_embedding"]

SPECIALS = ("[PAD]", "[UNK]", "[CLS]", "[SEP]")
#: Words every tiny vocabulary has, so the tests' paraphrases are not all ``[UNK]``.
BASE_WORDS = ("press", "push", "hit", "tap", "the", "key", "button", "marked", "a", "c", "g", "letter", ".")


@dataclass
class TinyEncoder:
    encoder: Path
    tokenizer: Path
    vocab: dict[str, int]
    weights: np.ndarray  # (V, D) embedding rows


def build_text_encoder(
    out_dir: str | Path, dim: int, words: Iterable[str] = (), *, seed: int = 0, max_tokens: int = 16
) -> TinyEncoder:
    """Write ``out_dir/encoder.onnx`` and ``out_dir/tokenizer.json``; returns their paths."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    from tokenizers import Tokenizer, normalizers, pre_tokenizers, processors
    from tokenizers.models import WordLevel

    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    vocab: dict[str, int] = {}
    for w in (*SPECIALS, *(w.lower() for w in (*BASE_WORDS, *words))):
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(WordLevel(vocab, unk_token="[UNK]"))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", vocab["[CLS]"]), ("[SEP]", vocab["[SEP]"])]
    )
    tok.enable_truncation(max_length=max_tokens)
    tok.save(str(root / "tokenizer.json"))

    weights = np.random.default_rng(seed).normal(size=(len(vocab), dim)).astype(np.float32)
    ids, mask = ENCODER_INPUTS
    nodes = [
        helper.make_node("Gather", ["emb", ids], ["tok"], axis=0),  # (B, T, D)
        helper.make_node("Cast", [mask], ["m"], to=TensorProto.FLOAT),
        helper.make_node("Unsqueeze", ["m", "ax_last"], ["m3"]),  # (B, T, 1)
        helper.make_node("Mul", ["tok", "m3"], ["masked"]),
        helper.make_node("ReduceSum", ["masked", "ax_tokens"], ["num"], keepdims=0),  # (B, D)
        helper.make_node("ReduceSum", ["m3", "ax_tokens"], ["count"], keepdims=0),  # (B, 1)
        helper.make_node("Max", ["count", "eps_count"], ["count_c"]),
        helper.make_node("Div", ["num", "count_c"], ["pooled"]),
        helper.make_node("Mul", ["pooled", "pooled"], ["sq"]),
        helper.make_node("ReduceSum", ["sq", "ax_dim"], ["ss"], keepdims=1),
        helper.make_node("Sqrt", ["ss"], ["norm"]),
        helper.make_node("Max", ["norm", "eps_norm"], ["norm_c"]),
        helper.make_node("Div", ["pooled", "norm_c"], [ENCODER_OUTPUT]),
    ]
    inits = [
        numpy_helper.from_array(weights, "emb"),
        numpy_helper.from_array(np.array([-1], np.int64), "ax_last"),
        numpy_helper.from_array(np.array([1], np.int64), "ax_tokens"),
        numpy_helper.from_array(np.array([1], np.int64), "ax_dim"),
        numpy_helper.from_array(np.array(1e-9, np.float32), "eps_count"),
        numpy_helper.from_array(np.array(1e-12, np.float32), "eps_norm"),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_text_encoder",
        [
            helper.make_tensor_value_info(ids, TensorProto.INT64, ["B", "T"]),
            helper.make_tensor_value_info(mask, TensorProto.INT64, ["B", "T"]),
        ],
        [helper.make_tensor_value_info(ENCODER_OUTPUT, TensorProto.FLOAT, ["B", dim])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="csp-fixture")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(root / "encoder.onnx"))
    return TinyEncoder(root / "encoder.onnx", root / "tokenizer.json", vocab, weights)


def reference_embedding(enc: TinyEncoder, text: str, max_tokens: int) -> np.ndarray:
    """What the tiny encoder should give for ``text``, computed without the code under test.

    Only exact for texts of ASCII words and the punctuation the tests use (the tokenizer's
    own pre-tokenizer handles the rest of Unicode).
    """
    words = re.findall(r"\w+|[^\w\s]+", text.lower())
    body = [enc.vocab.get(w, enc.vocab["[UNK]"]) for w in words][: max_tokens - 2]
    ids = [enc.vocab["[CLS]"], *body, enc.vocab["[SEP]"]]
    pooled = enc.weights[ids].mean(axis=0)
    return (pooled / np.linalg.norm(pooled)).astype(np.float32)
