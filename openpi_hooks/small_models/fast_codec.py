"""The FAST action tokenizer (Pertsch et al. 2025), fitted locally on demonstration chunks.

openpi's ``FASTTokenizer`` downloads its action codec from the Hugging Face hub; this module
fits one here with the same ``__call__`` / ``decode`` interface. Encoding one normalised chunk
``[H, a]``: a DCT-II along time (orthonormal), times ``scale``, rounded to integers, flattened
frequency-major (all ``a`` dims of frequency 0, then of frequency 1, ...), each integer offset by
the smallest coefficient seen in fitting and written as one character, and the string compressed
by a byte-pair-encoding model (``tokenizers``' BPE, no pre-tokenizer) fitted on the chunks.
Decoding reverses each step; a malformed sequence still decodes to ``[H, a]`` (missing
coefficients are zero, extra ones dropped).

Coefficients outside the fitted range are clipped to it. Inside it the only loss is the rounding:
each coefficient is off by at most ``0.5 / scale``, and since the orthonormal inverse DCT keeps
norms, a decoded dim's error over the chunk has Euclidean norm at most ``0.5 * sqrt(H) / scale``.

Usage::

    codec = FASTCodec.fit(chunks, vocab_size=512, scale=10.0)   # chunks: [N, H, a]
    tokens = codec(chunks[:2])                                    # list of 2 token lists
    actions = codec.decode(tokens, time_horizon=H, action_dim=a)  # [2, H, a]
    codec.save(directory); FASTCodec.load(directory) == codec
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

from jaxtyping import Float
import numpy as np
import scipy.fft
import tokenizers
from tokenizers import models as _bpe_models
from tokenizers import trainers as _bpe_trainers

from safe_jax.shared import atomic
from safe_jax.shared.errors import SafeJaxError

CODEC_FILE = "fast_codec.json"
FORMAT_VERSION = 1
DEFAULT_SCALE = 10.0
_FIRST_CHAR = 0x100  # coefficient - min_coef -> chr(_FIRST_CHAR + it); below the surrogates for any sane range
_MAX_CHARS = 0xD800 - _FIRST_CHAR


class FASTCodecError(SafeJaxError, ValueError):
    """The chunks cannot fit a codec, or a stored codec is unreadable; the message says why."""


def dct_coefficients(chunks: Float[np.ndarray, "n h a"], scale: float) -> np.ndarray:
    """Integer FAST coefficients ``round(scale * DCT-II_ortho(chunk, along time))``, shape [n, h, a]."""
    return np.round(scale * scipy.fft.dct(np.asarray(chunks, np.float64), axis=1, norm="ortho")).astype(np.int64)


def inverse_dct(coefficients: Float[np.ndarray, "h a"], scale: float) -> np.ndarray:
    """A chunk [h, a] from its (scaled) coefficients: the inverse of :func:`dct_coefficients` before rounding."""
    return scipy.fft.idct(np.asarray(coefficients, np.float64) / scale, axis=0, norm="ortho")


@dataclasses.dataclass(frozen=True)
class FASTCodec:
    """A fitted FAST codec: DCT scale, coefficient range, the chunk shape it was fitted on, and the
    BPE model (``tokenizers`` JSON). Immutable; equal codecs encode and decode alike."""

    scale: float
    min_coef: int
    max_coef: int
    time_horizon: int
    action_dim: int
    bpe_json: str

    @classmethod
    def fit(cls, chunks: Float[np.ndarray, "n h a"], *, vocab_size: int, scale: float = DEFAULT_SCALE) -> FASTCodec:
        """Fit on normalised action chunks [n, H, a]: the coefficient range, then BPE merges up to
        ``vocab_size`` tokens (fewer when the chunks have no more pairs to merge)."""
        chunks = np.asarray(chunks, np.float64)
        if chunks.ndim != 3 or chunks.shape[0] == 0 or not np.all(np.isfinite(chunks)):
            raise FASTCodecError(f"FAST fitting needs finite chunks [n>0, H, a], got shape {chunks.shape}")
        if scale <= 0:
            raise FASTCodecError(f"FAST scale must be positive, got {scale}")
        coefs = dct_coefficients(chunks, scale)
        lo, hi = int(coefs.min()), int(coefs.max())
        n_chars = hi - lo + 1
        if n_chars > _MAX_CHARS:
            raise FASTCodecError(f"coefficients span {n_chars} integers (scale {scale}): normalise the actions first")
        if vocab_size < n_chars:
            raise FASTCodecError(
                f"vocab_size {vocab_size} is below the {n_chars} distinct coefficient values in [{lo}, {hi}] "
                "(each needs a token): raise vocab_size or lower scale"
            )
        alphabet = [chr(_FIRST_CHAR + i) for i in range(n_chars)]
        bpe = tokenizers.Tokenizer(_bpe_models.BPE())
        trainer = _bpe_trainers.BpeTrainer(
            vocab_size=vocab_size, min_frequency=2, initial_alphabet=alphabet, limit_alphabet=n_chars,
            show_progress=False, special_tokens=[],
        )
        texts = [_to_text(c, lo) for c in coefs]
        bpe.train_from_iterator(texts, trainer=trainer, length=len(texts))
        return cls(float(scale), lo, hi, chunks.shape[1], chunks.shape[2], bpe.to_str())

    @functools.cached_property
    def _bpe(self) -> tokenizers.Tokenizer:
        return tokenizers.Tokenizer.from_str(self.bpe_json)

    @property
    def vocab_size(self) -> int:
        """Number of action tokens (ids ``0 .. vocab_size - 1``)."""
        return self._bpe.get_vocab_size()

    def __call__(self, actions: Float[np.ndarray, "b h a"]) -> list[list[int]]:
        """Token ids of each chunk of ``actions`` [b, H, a] (normalised)."""
        coefs = np.clip(dct_coefficients(actions, self.scale), self.min_coef, self.max_coef)
        return [self._bpe.encode(_to_text(c, self.min_coef)).ids for c in coefs]

    def decode(
        self, tokens: list[list[int]], *, time_horizon: int, action_dim: int
    ) -> Float[np.ndarray, "b h a"]:
        """Chunks [b, time_horizon, action_dim] of token lists; unknown ids are skipped."""
        out = []
        for seq in tokens:
            ints = self.coefficients(seq).astype(np.float64)
            ints = np.concatenate([ints, np.zeros(-len(ints) % action_dim)])
            rows = ints.reshape(-1, action_dim)[:time_horizon]
            rows = np.concatenate([rows, np.zeros((time_horizon - len(rows), action_dim))])
            out.append(inverse_dct(rows, self.scale))
        return np.stack(out).astype(np.float32) if out else np.zeros((0, time_horizon, action_dim), np.float32)

    def coefficients(self, tokens: list[int]) -> np.ndarray:
        """The flat integer coefficients (frequency-major) one token list stands for; ids that are
        no token of this codec are skipped."""
        pieces = (self._bpe.id_to_token(int(t)) for t in tokens if int(t) >= 0)
        text = "".join(p for p in pieces if p is not None)
        return np.asarray([ord(ch) - _FIRST_CHAR + self.min_coef for ch in text], np.int64)

    def save(self, directory: str | os.PathLike) -> Path:
        """Write the codec as ``directory / CODEC_FILE`` (atomically); returns that path."""
        record = {"format": FORMAT_VERSION, **dataclasses.asdict(self)}
        return atomic.write_text(Path(directory) / CODEC_FILE, json.dumps(record, indent=1, sort_keys=True))

    @classmethod
    def load(cls, directory: str | os.PathLike) -> FASTCodec:
        path = Path(directory) / CODEC_FILE
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise FASTCodecError(f"cannot read the FAST codec {path}: {e}") from e
        if record.pop("format", None) != FORMAT_VERSION:
            raise FASTCodecError(f"{path} is not a FAST codec of format {FORMAT_VERSION}")
        fields = {f.name for f in dataclasses.fields(cls)}
        if set(record) != fields:
            raise FASTCodecError(f"{path} has fields {sorted(record)}, expected {sorted(fields)}")
        return cls(**record)


def _to_text(coefs: np.ndarray, min_coef: int) -> str:
    """One chunk's [H, a] integer coefficients as characters, frequency-major (row-major flatten)."""
    return "".join(chr(_FIRST_CHAR + int(v) - min_coef) for v in coefs.reshape(-1))
