"""openpi's PaliGemma prompt tokenizer over a small sentencepiece model trained locally.

The real tokenizer downloads PaliGemma's model at run time, which a machine without network
cannot. :func:`sentencepiece_model` trains (once, cached on disk) a real sentencepiece BPE model
with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3) over LIBERO-like prompts, its
vocabulary filled to exactly ``vocab_size`` by ``<unusedN>`` symbols (ids 4 and up; the learned
pieces follow them at the top).

:class:`LocalFASTTokenizer` is openpi's FAST tokenizer over such a model and a locally fitted
:class:`~openpi_hooks.small_models.fast_codec.FASTCodec`. openpi maps action token ``t`` to the
PaliGemma id ``vocab - 1 - skip - t``; here ``skip`` is the number of learned pieces above the
``<unusedN>`` block, so every action token lands on an atomic ``<unusedN>`` symbol. Its prompts
need the model trained with ``keep_whitespace=True``: like PaliGemma's own model (no dummy
prefix, whitespace kept as written), so that "Action: " followed by action tokens decodes and
re-encodes to the same ids, which openpi's ``extract_actions`` relies on.

Two users: :mod:`openpi_hooks.small_models.tiny` (tests, ``policy:tiny``) and the model organism, which copies
the model file into its checkpoint (so a trained organism does not depend on this cache).
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
import re
import tempfile

import numpy as np
from openpi.models import tokenizer as _tokenizer
import sentencepiece

from openpi_hooks.small_models.fast_codec import FASTCodec, FASTCodecError

DEFAULT_VOCAB_SIZE = 1024

# The training corpus: LIBERO's instruction words plus openpi's prompt scaffolding. Changing it
# changes the cache tag below, so a changed corpus never reuses an old model.
_CORPUS_WORDS = (
    "put both the alphabet soup and tomato sauce in basket cream cheese box butter turn on stove moka pot "
    "black bowl bottom drawer of cabinet close it white mug left plate yellow right pick up book place back "
    "compartment caddy chocolate pudding to microwave open top middle ketchup salad dressing bbq wine bottle "
    "rack on top of ramekin cookie flat stove task state action do something"
).split()
_BASE_PIECES = 300  # pieces BPE learns from the corpus; the rest of the vocabulary is filler symbols


def sentencepiece_model(
    vocab_size: int = DEFAULT_VOCAB_SIZE, cache_dir: str | os.PathLike | None = None, *, keep_whitespace: bool = False
) -> Path:
    """Train (once; cached by vocab size, normalisation and corpus) the sentencepiece model; returns
    its ``.model`` path. ``keep_whitespace``: PaliGemma's normalisation (no dummy prefix, spaces kept
    as written) instead of sentencepiece's default (dummy prefix, extra spaces removed).

    Cache: ``cache_dir``, else ``$SAFE_JAX_TINY_CACHE``, else ``<tmp>/safe_jax_tiny``."""
    cache = Path(cache_dir or os.environ.get("SAFE_JAX_TINY_CACHE", Path(tempfile.gettempdir()) / "safe_jax_tiny"))
    cache.mkdir(parents=True, exist_ok=True)
    version = "v1-ws" if keep_whitespace else "v1"
    tag = hashlib.sha1(f"{version}-{vocab_size}-{' '.join(_CORPUS_WORDS)}".encode()).hexdigest()[:10]
    path = cache / f"sp_{vocab_size}_{tag}.model"
    if path.exists():
        return path
    if vocab_size <= _BASE_PIECES + 8:
        raise ValueError(f"vocab_size must exceed {_BASE_PIECES + 8}, got {vocab_size}")
    rng = np.random.default_rng(0)
    sentences = []
    for _ in range(2000):
        words = rng.choice(_CORPUS_WORDS, size=rng.integers(3, 9))
        nums = " ".join(str(n) for n in rng.integers(0, 256, size=rng.integers(0, 9)))
        sentences.append(f"Task: {' '.join(words)}, State: {nums};\nAction: {nums}|")
    out = io.BytesIO()
    normalisation = {}
    if keep_whitespace:
        normalisation = {"add_dummy_prefix": False, "remove_extra_whitespaces": False,
                         "normalization_rule_name": "identity"}
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences),
        model_writer=out,
        vocab_size=vocab_size,
        model_type="bpe",
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        user_defined_symbols=[f"<unused{i}>" for i in range(vocab_size - _BASE_PIECES)],
        hard_vocab_limit=False,
        byte_fallback=False,
        minloglevel=2,
        **normalisation,
    )
    sp = sentencepiece.SentencePieceProcessor(model_proto=out.getvalue())
    if sp.vocab_size() != vocab_size:
        raise RuntimeError(f"local sentencepiece model has {sp.vocab_size()} pieces, wanted {vocab_size}")
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(out.getvalue())
    os.replace(tmp, path)  # atomic: concurrent test workers may race here
    return path


def load_sentencepiece(path: str | os.PathLike) -> sentencepiece.SentencePieceProcessor:
    """A sentencepiece processor over the model file at ``path`` (read into memory)."""
    return sentencepiece.SentencePieceProcessor(model_proto=Path(path).read_bytes())


class LocalPaligemmaTokenizer(_tokenizer.PaligemmaTokenizer):
    """openpi's PaliGemma prompt tokenizer over ``model_path`` (default: :func:`sentencepiece_model`)."""

    def __init__(self, max_len: int = 48, model_path: str | os.PathLike | None = None):
        # openpi's __init__ downloads its model; set the two attributes its methods read instead
        self._max_len = max_len
        self._tokenizer = load_sentencepiece(model_path if model_path else sentencepiece_model())


def unused_id_range(sp: sentencepiece.SentencePieceProcessor) -> tuple[int, int]:
    """(lowest, highest) id of the contiguous ``<unusedN>`` block of a local model."""
    ids = [i for i in range(sp.vocab_size()) if _UNUSED.fullmatch(sp.id_to_piece(i))]
    if not ids or ids[-1] - ids[0] + 1 != len(ids):
        raise FASTCodecError("the sentencepiece model has no contiguous <unusedN> block for FAST's action tokens")
    return ids[0], ids[-1]


_UNUSED = re.compile(r"<unused\d+>")


class LocalFASTTokenizer(_tokenizer.FASTTokenizer):
    """openpi's FAST tokenizer over a local sentencepiece model (default: the ``keep_whitespace``
    :func:`sentencepiece_model`) and a fitted :class:`FASTCodec`; raises
    :class:`~openpi_hooks.small_models.fast_codec.FASTCodecError` when the codec has more tokens than the
    model's ``<unusedN>`` block."""

    def __init__(self, max_len: int, *, codec: FASTCodec, model_path: str | os.PathLike | None = None):
        # openpi's __init__ downloads both models; set the attributes its methods read instead
        self._max_len = max_len
        self._paligemma_tokenizer = load_sentencepiece(
            model_path if model_path else sentencepiece_model(keep_whitespace=True))
        lo, hi = unused_id_range(self._paligemma_tokenizer)
        if codec.vocab_size > hi - lo + 1:
            raise FASTCodecError(
                f"the FAST codec has {codec.vocab_size} tokens but the prompt vocabulary has room for "
                f"{hi - lo + 1} (its <unusedN> block): fit the codec with vocab_size <= {hi - lo + 1}"
            )
        self._fast_tokenizer = codec
        self._fast_skip_tokens = self._paligemma_tokenizer.vocab_size() - 1 - hi
