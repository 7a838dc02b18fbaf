"""Answering multiple-choice questions by likelihood (evaluation.mcq_answer: likelihood)."""

from __future__ import annotations

import torch

from tracklmm.evaluation.inference import choose_options, generate_answers, mcq_stem
from tracklmm.inputs.collate import Collator
from tracklmm.inputs.examples import Example
from tracklmm.model.config import load_preset
from tracklmm.model.lmm import TrackLMM
from tracklmm.model.prompt import IGNORE
from tracklmm.model.tokenizer import train_bpe

STEM = "<image>\nWhat is the moving status of object <c1,CAM_FRONT,452.3,710.0>?"
SUFFIX = " Please select the correct answer from the following options:"
OPTIONS = ["Going ahead.", "Stopped.", "Turn left.", "Back up."]


def mcq(qa_id: str, order: list[int]) -> Example:
    listed = " ".join(f"{letter}. {OPTIONS[i]}" for letter, i in zip("ABCD", order))
    return Example(qa_id, "frame", f"{STEM}{SUFFIX} {listed}", "A", ("cam.jpg",) * 6)


def setup(tmp_path):
    corpus = [f"{STEM} {option}" for option in OPTIONS] * 20 + ["What should the ego do? Keep going."] * 20
    tokenizer = train_bpe(corpus, vocab_size=300, directory=tmp_path / "tok")
    torch.manual_seed(0)
    cfg = load_preset("tiny").with_changes(variant="image", **{"llm.vocab_size": len(tokenizer)})
    model = TrackLMM(cfg, with_clip=False).eval()
    features = {"cam.jpg": torch.randn(17, cfg.clip.token_dim, generator=torch.Generator().manual_seed(1))}
    collate = Collator(tokenizer, features, None, max_length=128, with_tracks=False)
    return model, tokenizer, features, collate


def summed_logp(model, collate, example: Example) -> float:
    """log P(answer | question), one example at a time, from the causal LM loss."""
    batch = collate([example])
    n = int((batch["labels"][:, 1:] != IGNORE).sum())
    with torch.no_grad():
        return -float(model(batch)["loss"]) * n


def test_mcq_stem_splits_the_options_off():
    stem, choices = mcq_stem(mcq("q", [0, 1, 2, 3]).question)
    assert stem == STEM and choices == dict(zip("ABCD", OPTIONS))
    assert mcq_stem(STEM) is None


def test_the_likeliest_option_is_chosen_whatever_its_letter(tmp_path):
    model, tokenizer, features, collate = setup(tmp_path)
    scores = [summed_logp(model, collate, Example("q", "frame", STEM, option, ("cam.jpg",) * 6)) for option in OPTIONS]
    best = OPTIONS[max(range(4), key=scores.__getitem__)]
    assert len(set(scores)) == 4  # a tie would make the check below vacuous
    orders = [[0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2]]
    examples = [mcq(f"q{k}", order) for k, order in enumerate(orders)]
    examples.insert(1, Example("open", "frame", "<image>\nWhat should the ego do?", "Keep going.", ("cam.jpg",) * 6))
    letters = choose_options(model, collate, examples, batch_size=5, device=torch.device("cpu"))
    assert sorted(letters) == [0, 2, 3]  # the open question is not a multiple-choice one
    for index, order in zip((0, 2, 3), orders):
        assert OPTIONS[order["ABCD".index(letters[index])]] == best

    settings = {"features": features, "windows": None, "batch_size": 4, "max_new_tokens": 4, "max_length": 128}
    answers, timing = generate_answers(model, tokenizer, examples, **settings, track_source="tracker", mcq="likelihood")
    assert [answers[i] for i in (0, 2, 3)] == [letters[i] for i in (0, 2, 3)]
    assert timing["mcq_answer"] == "likelihood" and timing["mcqs_by_likelihood"] == 3
    generated, _ = generate_answers(model, tokenizer, examples, **settings, track_source="tracker")
    assert generated[1] == answers[1]  # the open question is generated either way
