"""Prediction and question files, checked: every id answered once, answers strings, tags present."""

from __future__ import annotations

from pathlib import Path

from tracklmm.data.drivelm import load_drivelm
from tracklmm.data.drivelm_format import check_test_format, frame_questions
from tracklmm.errors import InputError, StageFailure
from tracklmm.io import read_json


def load_questions(path: str | Path) -> dict:
    """A test-format questions file (every QA tagged 0 accuracy / 1 judge / 2 language / 3 match;
    answers on every QA or on none: the test set)."""
    path = Path(path)
    if path.is_file() and path.stat().st_size > MAX_FILE_BYTES:
        raise InputError(f"{path.stat().st_size} bytes: a questions file is at most {MAX_FILE_BYTES}", file=path)
    data = load_drivelm(path, questions_only=True)
    check_test_format(data, file=path)
    return data


def has_answers(questions: dict, *, file: str | Path) -> bool:
    """True if every question has its ground-truth answer, False for a questions-only file."""
    return check_test_format(questions, file=file)


def question_tags(questions: dict) -> dict[str, int]:
    counts: dict[str, int] = {}
    for entry in questions.values():
        for content in entry["key_frames"].values():
            for qa in frame_questions(content):
                key = f"tag_{qa['tag'][0]}"
                counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items()))


MAX_ANSWER_CHARS = 2000  # DriveLM answers are a few sentences; longer ones are cut (and counted)
MAX_FILE_BYTES = 512 * 2**20


def load_predictions(path: str | Path, questions: dict, *, counts: dict | None = None) -> dict[str, str]:
    """{id: answer} for every question, checked; answers beyond MAX_ANSWER_CHARS are cut to it and
    counted in ``counts["truncated_answers"]`` (a runaway generation never costs minutes of
    scoring); predictions for ids the questions do not have are refused (another split's file?)."""
    path = Path(path)
    if path.is_file() and path.stat().st_size > MAX_FILE_BYTES:
        raise InputError(f"{path.stat().st_size} bytes: a predictions file is at most {MAX_FILE_BYTES}", file=path)
    raw = read_json(path, what="predictions file")
    if isinstance(raw, dict) and isinstance(raw.get("results"), list):
        raw = raw["results"]  # a submission file wraps the list
    if not isinstance(raw, list):
        raise InputError("expected a list of {id, question, answer}", file=path, field="(top level)")
    answers: dict[str, str] = {}
    truncated = 0
    for n, item in enumerate(raw):
        if not isinstance(item, dict) or not isinstance(item.get("id"), str):
            raise InputError("entry without a string 'id'", file=path, field=f"[{n}]")
        qa_id = item["id"]
        if qa_id in answers:
            raise InputError("duplicate id", file=path, field=f"{qa_id}")
        if not isinstance(item.get("answer"), str):
            raise InputError("answer must be a string", file=path, field=f"{qa_id}.answer")
        answer = item["answer"]
        if len(answer) > MAX_ANSWER_CHARS:
            answer, truncated = answer[:MAX_ANSWER_CHARS], truncated + 1
        answers[qa_id] = answer
    wanted = set()
    for scene, entry in questions.items():
        for frame, content in entry["key_frames"].items():
            for i, _ in enumerate(frame_questions(content)):
                if f"{scene}_{frame}_{i}" not in answers:
                    raise InputError("no prediction for this question", file=path, field=f"{scene}_{frame}_{i}")
                wanted.add(f"{scene}_{frame}_{i}")
    extra = sorted(set(answers) - wanted)
    if extra:
        raise InputError(
            f"{len(extra)} prediction(s) for ids the questions file does not have (predictions of another split?)",
            file=path,
            field=extra[0],
        )
    if counts is not None:
        counts["truncated_answers"] = truncated
    return answers


def question_ids(questions: dict) -> dict[str, str]:
    """{id: question as DriveLM's route writes it ("<image>\\n" + Q)} of a test-format file, ids
    ``<scene>_<frame>_<i>`` numbered as the challenge numbers them."""
    return {
        f"{scene}_{frame}_{i}": "<image>\n" + qa["Q"]
        for scene, entry in questions.items()
        for frame, content in entry["key_frames"].items()
        for i, qa in enumerate(frame_questions(content))
    }


def predictions_of(examples, answers: list[str]) -> list[dict]:
    """DriveLM's prediction records (its demo.py): id, the question as the LLaMA record's human
    turn words it ("<image>\\n" kept), the answer."""
    return [{"id": e.qa_id, "question": e.question, "answer": a} for e, a in zip(examples, answers)]


def submission(wrapper: dict, method: str, predictions: list[dict]) -> dict:
    """The challenge's file (challenge/prepare_submission.py): the wrapper's fields, then results."""
    return {**wrapper, "method": method, "results": predictions}


def check_predictions_cover(questions: dict, predictions: list[dict], *, file) -> None:
    """The predictions are a function of the questions file: the same ids, each question as the
    file words it. A mismatch is our bug (a filter that renumbered), never the user's input."""
    expected = question_ids(questions)
    given = {p["id"]: p["question"] for p in predictions}
    if len(given) != len(predictions) or set(given) != set(expected):
        missing, extra = sorted(set(expected) - set(given)), sorted(set(given) - set(expected))
        raise StageFailure(
            f"the predictions do not answer {file} id for id ({len(missing)} missing, e.g. {missing[:1]}; "
            f"{len(extra)} not in it, e.g. {extra[:1]}); nothing was written"
        )
    changed = [qa_id for qa_id, question in expected.items() if given[qa_id] != question]
    if changed:
        raise StageFailure(
            f"{len(changed)} prediction(s) carry another question than {file} (e.g. {changed[0]}); nothing was written"
        )
