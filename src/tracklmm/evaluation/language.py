"""BLEU-1..4, ROUGE-L and CIDEr through pycocoevalcap, after the Stanford PTB tokenizer (Java).

Where Java is missing a fallback tokenizer (lower-case, punctuation removed, split on white
space) is used and said so: its scores are not comparable with the leaderboard's.
"""

from __future__ import annotations

import re
import shutil
import string

PTB = "ptb"
FALLBACK = "fallback (lower-case, punctuation removed; not comparable)"
KEYS = ("Bleu_1", "Bleu_2", "Bleu_3", "Bleu_4", "ROUGE_L", "CIDEr")


def _fallback_tokenize(items: dict[str, list[str]]) -> dict[str, list[str]]:
    table = str.maketrans("", "", string.punctuation)
    return {key: [" ".join(text.lower().translate(table).split()) for text in texts] for key, texts in items.items()}


def tokenize(items: dict[str, list[str]]) -> tuple[dict[str, list[str]], str]:
    if shutil.which("java") is None:
        return _fallback_tokenize(items), FALLBACK
    # pycocoevalcap (and its Java tokenizer) only where language metrics are computed
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    wrapped = {key: [{"caption": text} for text in texts] for key, texts in items.items()}
    return PTBTokenizer().tokenize(wrapped), PTB


def one_line(text: str) -> str:
    """Every line separator (LF, CR, CR LF, VT, FF, NEL, U+2028, U+2029, the file / group / record
    separators) as one space: the PTB tokenizer reads one caption per line, so a separator inside
    an answer would split it and shift every later answer against its reference."""
    return " ".join(text.splitlines())


def language_scores(answers: list[str], references: list[str]) -> dict:
    """Corpus-level scores for aligned answer / reference lists (one reference per item), both
    normalised to one line each (``one_line``)."""
    answers, references = [one_line(a) for a in answers], [one_line(r) for r in references]
    # pycocoevalcap (and its Java tokenizer) only where language metrics are computed
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge

    if not answers:
        return {"n": 0, "tokenizer": None, **{key: None for key in KEYS}}
    ids = [str(i) for i in range(len(answers))]
    tokens, tokenizer = tokenize(
        {**{f"a{i}": [a] for i, a in zip(ids, answers)}, **{f"r{i}": [r] for i, r in zip(ids, references)}}
    )
    # An empty answer makes pycocoevalcap's BLEU divide by zero; one space keeps its length at 0.
    res = {i: [tokens[f"a{i}"][0] or " "] for i in ids}
    gts = {i: [tokens[f"r{i}"][0] or " "] for i in ids}
    bleu, bleu_items = Bleu(4).compute_score(gts, res, verbose=0)
    rouge, rouge_items = Rouge().compute_score(gts, res)
    cider, cider_items = Cider().compute_score(gts, res)
    # Each item's share of the language term (sentence BLEU, ROUGE-L, CIDEr): for its interval only.
    per_item = [
        float(sum(bleu_items[n][i] for n in range(4)) / 4 / 3 + rouge_items[i] / 3 + cider_items[i] / 10 / 3)
        for i in range(len(ids))
    ]
    return {
        "n": len(answers),
        "tokenizer": tokenizer,
        "Bleu_1": bleu[0],
        "Bleu_2": bleu[1],
        "Bleu_3": bleu[2],
        "Bleu_4": bleu[3],
        "ROUGE_L": float(rouge),
        "CIDEr": float(cider),
        "_per_item": per_item,
    }


def language_term(scores: dict) -> float:
    """The challenge's language term: mean BLEU / 3 + ROUGE-L / 3 + CIDEr / 10 / 3 (by name, not by
    dict position as the reference does)."""
    return sum(scores[f"Bleu_{n}"] for n in range(1, 5)) / 4 / 3 + scores["ROUGE_L"] / 3 + scores["CIDEr"] / 10 / 3


NUMBER = re.compile(r"\d+\.\d+")
