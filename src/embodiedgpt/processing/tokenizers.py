"""Tokenizers: load a local Hugging Face tokenizer, or train a small byte-level BPE one on a corpus.

Trained tokenizers exist because no LLaMA or BERT vocabulary can be downloaded here: tests and the demo train
their own. They reserve the first ids for the special tokens, matching the `tiny` and `demo` presets.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

PAD, BOS, EOS, UNK, IMAGE, VIDEO = "<pad>", "<s>", "</s>", "<unk>", "<image>", "<video>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK, IMAGE, VIDEO)  # ids 0..5 in trained tokenizers


def train_tokenizer(texts: Iterable[str], vocab_size: int) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer of at most `vocab_size` entries (it never meets an unknown character)."""
    alphabet = pre_tokenizers.ByteLevel.alphabet()
    if vocab_size < len(alphabet) + len(SPECIAL_TOKENS):
        raise ValueError(f"vocab_size must be at least {len(alphabet) + len(SPECIAL_TOKENS)}, got {vocab_size}")
    tokenizer = Tokenizer(models.BPE(unk_token=UNK))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), initial_alphabet=alphabet, show_progress=False
    )
    tokenizer.train_from_iterator(texts, trainer=trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        bos_token=BOS,
        eos_token=EOS,
        pad_token=PAD,
        unk_token=UNK,
        extra_special_tokens=[IMAGE, VIDEO],
    )


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """A tokenizer from a local folder, with a clear error where there is none."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"tokenizer folder not found: {path}")
    try:  # never run a folder's own code: transformers would ask on the terminal whether to run an auto_map file
        return AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=False)
    except Exception as error:  # the tokenizers library raises a bare Exception for a broken tokenizer.json
        if "trust_remote_code" not in str(error):
            first = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise ValueError(f"tokenizer folder {path} cannot be read: {first}") from error
        refused = "refused: no code from a model folder is run"
        raise ValueError(f"tokenizer folder {path} needs its own Python code (auto_map); {refused}") from None


def ensure_visual_tokens(tokenizer: PreTrainedTokenizerBase) -> int:
    """Add `<image>` and `<video>` as special tokens where missing; returns how many were added."""
    missing = [t for t in (IMAGE, VIDEO) if t not in tokenizer.get_vocab()]
    added = tokenizer.add_tokens(missing, special_tokens=True) if missing else 0
    ensure_pad_token(tokenizer)
    return added


def ensure_pad_token(tokenizer: PreTrainedTokenizerBase) -> None:
    """Batches need a pad token; LLaMA's tokenizer has none, so reuse its unknown (or end) token."""
    if tokenizer.pad_token is None:
        tokenizer.pad_token = tokenizer.unk_token or tokenizer.eos_token
