"""Word-level tokenizer with one token per answer integer and a character fallback.

Text is split on single spaces into words. A word is one token when the vocabulary holds it
(stored as "▁word": the "▁" marks the space before it, as in SentencePiece), otherwise its
trailing punctuation ("?", ":", ".", ",", ...) is split off into its own tokens and the core
is either a known word or is spelled out as "▁" followed by one token per character. So
unseen words never crash and never collapse into a single unknown id, and
`decode(encode(text)) == text` for any printable-ASCII text (characters outside it map to
<unk>). Every integer that any task answers with (data.prompts.answer_integers(), which
includes every action value -10..10) is a single token, as PaLI-X has a token per integer.

The vocabulary is built from an iterable of texts (instruction templates and prompts) and is
saved as JSON beside each checkpoint, so a model always decodes with the tokenizer it learned.
"""

from __future__ import annotations

import json
import string
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from data import prompts
from data.store import atomic_write
from langtable import codec, objects, tasks

PAD, BOS, EOS, UNK = "<pad>", "<bos>", "<eos>", "<unk>"
SPECIALS = (PAD, BOS, EOS, UNK)
PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3
SPACE = "▁"
PUNCT = "?:.,!;"
# Printable ASCII except space and the characters that are whitespace: the fallback alphabet.
CHARS = tuple(c for c in string.printable if c not in string.whitespace)


def _words_of(text: str) -> list[str]:
    """The vocabulary entries a text contributes: whole words and their punctuation-stripped cores."""
    out = []
    for w in text.split(" "):
        core = w.rstrip(PUNCT)
        if core:
            out.append(core)
        if w and w != core and not core.lstrip("-").isdigit():
            out.append(w)  # e.g. "Q:", one token instead of two
    return out


def default_corpus() -> list[str]:
    """Texts the default vocabulary is built from: every prompt, the block names and every
    training-split instruction (block1 and block8 scenes cover every word). Held-out test
    words and the odd objects' names are deliberately absent: at evaluation they are spelled
    with the character fallback, as any unseen word is."""
    texts = [
        prompts.action_prompt("", np.array([0.3, 0.0])),
        prompts.instruction_prompt(),
        prompts.position_prompt(),
        prompts.timesteps_prompt(),
        prompts.success_prompt(""),
        prompts.goal_prompt(""),
        prompts.YES,
        prompts.NO,
    ]
    texts += [s.phrase + " block" for s in objects.BLOCKS.values()]
    for family in tasks.FAMILIES:
        for mode in ("block1", "block8"):
            texts += sorted(tasks.enumerate_instructions(family, mode, "train"))
    return texts


def integer_layout() -> tuple[int, tuple[int, ...]]:
    """Where Tokenizer.build puts the integer tokens: (id of the first, the integers in id order).
    The model's numeric embedding (model.vla.integer_features) reads token values from it."""
    return len(SPECIALS), prompts.answer_integers()


class Tokenizer:
    """Maps text <-> int32 ids. ids: 0 pad, 1 bos, 2 eos, 3 unk, then integers, words, chars."""

    def __init__(self, pieces: list[str]):
        if tuple(pieces[: len(SPECIALS)]) != SPECIALS:
            raise ValueError(f"tokenizer vocabulary must start with {SPECIALS}, got {pieces[:4]}")
        if len(set(pieces)) != len(pieces):
            raise ValueError("tokenizer vocabulary has duplicate pieces")
        self.pieces = list(pieces)
        self.ids = {p: i for i, p in enumerate(self.pieces)}
        missing = [c for c in (SPACE, *CHARS) if c not in self.ids]
        if missing:
            raise ValueError(f"tokenizer vocabulary lacks fallback characters {missing[:5]}")
        # The action grammar: the token of each value -10..10, in order.
        self.action_ids = self.int_ids(codec.VALUES)

    def int_ids(self, values) -> np.ndarray:
        """int32 ids of these integers' tokens (each is one token; KeyError names a missing one)."""
        return np.array([self.ids[SPACE + str(int(v))] for v in values], np.int32)

    @classmethod
    def build(cls, texts: Iterable[str] | None = None) -> Tokenizer:
        """Vocabulary from texts (default: `default_corpus()`), integers and fallback characters."""
        texts = default_corpus() if texts is None else list(texts)
        ints = [SPACE + str(v) for v in integer_layout()[1]]
        words = sorted({w for t in texts for w in _words_of(t)} - {p[1:] for p in ints})
        pieces = list(SPECIALS) + ints + [SPACE + w for w in words]
        pieces += [c for c in (SPACE, *CHARS) if c not in pieces]
        return cls(pieces)

    def __len__(self) -> int:
        return len(self.pieces)

    @property
    def vocab_size(self) -> int:
        return len(self.pieces)

    def _word(self, w: str) -> list[int]:
        if SPACE + w in self.ids:
            return [self.ids[SPACE + w]]
        core = w.rstrip(PUNCT)
        tail = w[len(core) :]
        if core and SPACE + core in self.ids:
            out = [self.ids[SPACE + core]]
        else:
            out = [self.ids[SPACE]] + [self.ids.get(c, UNK_ID) for c in core]
        return out + [self.ids[c] for c in tail]

    def encode(self, text: str, bos: bool = False, eos: bool = False) -> list[int]:
        """Text -> ids (no padding)."""
        if not isinstance(text, str):
            raise ValueError(f"can only tokenize str, got {type(text).__name__}: {text!r}")
        ids = [BOS_ID] if bos else []
        for w in text.split(" "):
            ids += self._word(w)
        return ids + ([EOS_ID] if eos else [])

    def decode(self, ids: Iterable[int]) -> str:
        """Ids -> text; stops at the first eos, skips pad/bos, <unk> becomes U+FFFD."""
        out = []
        for i in ids:
            i = int(i)
            if i == EOS_ID:
                break
            if i in (PAD_ID, BOS_ID):
                continue
            out.append("\ufffd" if i == UNK_ID else self.pieces[i])
        text = "".join(out).replace(SPACE, " ")
        return text[1:] if text.startswith(" ") else text

    def to_json(self) -> str:
        return json.dumps({"kind": "langtable-word-tokenizer", "version": 1, "pieces": self.pieces})

    @classmethod
    def from_json(cls, s: str) -> Tokenizer:
        d = json.loads(s)
        if not isinstance(d, dict) or d.get("kind") != "langtable-word-tokenizer" or "pieces" not in d:
            raise ValueError("not a langtable tokenizer JSON (missing kind/pieces)")
        if not isinstance(d["pieces"], list) or not all(isinstance(p, str) for p in d["pieces"]):
            raise ValueError("tokenizer pieces must be a list of strings")
        return cls(d["pieces"])

    def save(self, path: str | Path) -> None:
        atomic_write(Path(path), self.to_json().encode())

    @classmethod
    def load(cls, path: str | Path) -> Tokenizer:
        return cls.from_json(Path(path).read_text())
