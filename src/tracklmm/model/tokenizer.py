"""Tokenizers: the user's Llama tokenizer (real mode) or a small BPE trained on our corpus.

Both load through transformers, so the model and the training loop see one interface. Special
tokens of the trained one follow Llama's ids: <pad> 0, <s> 1, </s> 2, <unk> 3.
"""

from __future__ import annotations

from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from tracklmm.errors import InputError

SPECIAL = ["<pad>", "<s>", "</s>", "<unk>"]


def train_bpe(texts, vocab_size: int, directory: str | Path, *, split_digits: bool = False):
    """Byte-level BPE over texts, saved as tokenizer.json under directory; returns it loaded.
    ``split_digits``: every digit its own token, as Llama's tokenizer splits them, so a number is
    read digit by digit: without it a c-tag coordinate such as 452 is one token, a key a small
    model memorises its question by."""

    tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
    byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.pre_tokenizer = (
        pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=True), byte_level])
        if split_digits
        else byte_level
    )
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    tokenizer.train_from_iterator(texts, trainer=trainer)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer.save(str(directory / "tokenizer.json"))
    return load_tokenizer(directory)


def load_tokenizer(directory: str | Path):
    """A trained tokenizer.json, or a Hugging Face tokenizer directory (Llama-2), offline only."""
    # transformers only where a tokenizer, model or scheduler is built
    from transformers import AutoTokenizer, PreTrainedTokenizerFast

    directory = Path(directory)
    if not directory.is_dir():
        raise InputError("tokenizer directory not found", file=directory)
    try:
        if (directory / "tokenizer.json").is_file() and not (directory / "tokenizer_config.json").is_file():
            return PreTrainedTokenizerFast(
                tokenizer_file=str(directory / "tokenizer.json"),
                pad_token="<pad>",
                bos_token="<s>",
                eos_token="</s>",
                unk_token="<unk>",
            )
        tokenizer = AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    except Exception as err:  # tokenizers raises a bare Exception for a corrupt tokenizer.json
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise InputError(f"cannot load a tokenizer from this directory ({reason})", file=directory) from None
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.unk_token  # Llama-2 ships without a pad token
    return tokenizer
