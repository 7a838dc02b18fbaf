"""The prompt as LLaMA-Adapter V2 (and DriveLM's baseline, which fine-tunes it) trains and asks:
its template byte for byte, the question as the human turn gives it (``"<image>\n"`` kept), and
the answer appended to the prompt with no separator and tokenised with it as one string; the
loss falls on the answer tokens only (the prompt's own encoding gives its length)."""

from __future__ import annotations

import torch

PROMPT = (
    "Below is an instruction that describes a task. Write a response that appropriately completes the "
    "request.\n\n### Instruction:\n{question}\n\n### Response:"
)
IGNORE = -100


def format_prompt(question: str) -> str:
    return PROMPT.format(question=question)


def encode_for_training(tokenizer, question: str, answer: str, max_length: int) -> tuple[list[int], list[int]]:
    """(input ids, labels): BOS + encode(prompt + answer) + EOS, labels IGNORE over BOS and the
    prompt's tokens. Too long: the prompt is cut from the left, so the answer is never lost (the
    released code cuts the end, EOS included)."""
    prompt = format_prompt(question)
    whole = tokenizer.encode(prompt + answer, add_special_tokens=False)
    in_prompt = min(len(tokenizer.encode(prompt, add_special_tokens=False)), len(whole))
    prompt_ids, answer_ids = whole[:in_prompt], whole[in_prompt:] + [tokenizer.eos_token_id]
    room = max_length - 1 - len(answer_ids)
    if room < 1:
        answer_ids = answer_ids[: max_length - 2]
        room = 1
    prompt_ids = prompt_ids[-room:]
    ids = [tokenizer.bos_token_id] + prompt_ids + answer_ids
    labels = [IGNORE] * (1 + len(prompt_ids)) + answer_ids
    return ids, labels


def pad_batch(sequences: list[list[int]], pad: int, *, left: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad to one length; left padding for generation (the new tokens follow the prompt)."""
    length = max(len(s) for s in sequences)
    ids = torch.full((len(sequences), length), pad, dtype=torch.long)
    mask = torch.zeros((len(sequences), length), dtype=torch.long)
    for row, seq in enumerate(sequences):
        span = slice(length - len(seq), length) if left else slice(0, len(seq))
        ids[row, span] = torch.tensor(seq, dtype=torch.long)
        mask[row, span] = 1
    return ids, mask


def encode_prompts(tokenizer, questions: list[str], max_length: int) -> tuple[torch.Tensor, torch.Tensor]:
    sequences = [
        [tokenizer.bos_token_id] + tokenizer.encode(format_prompt(q), add_special_tokens=False)[-(max_length - 1) :]
        for q in questions
    ]
    return pad_batch(sequences, tokenizer.pad_token_id, left=True)
