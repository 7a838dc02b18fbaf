"""DriveLM test-format extraction, multiple-choice conversion and the LLaMA format.

Mirrors the reference challenge scripts (extract_data.py, convert_data.py, convert2llama.py):
per key frame, which QAs are kept, with which tag (0 accuracy, 1 judge, 2 language, 3 match),
and how the moving-status and behaviour questions become 4-option multiple choice. Two modes:

- ``reference``: the reference's behaviour, its defects included: the yes/no test is a substring
  test ("no" matches "None" and "notice"); a QA picked by two rules is one object appended twice,
  whose tag the second rule overwrites, so after the reference's JSON round trip it is two QAs with
  the last rule's tag (a moving-status QA the class-word rule also took: two MCQs tagged [0], each
  shuffled on its own); an answer missing from the option list is an error (the reference crashes
  there).
- ``fixed`` (default): a word test for yes/no, a QA is picked once, the class-word rule never takes
  the moving-status QA (an MCQ is never a language item), an answer missing from the option list
  still gets 3 distractors (counted in the stats).

The shuffling is seeded per question (the reference's is unseeded), so a rerun gives the same file.
"""

from __future__ import annotations

import copy
import random
import re
from collections import Counter

from tracklmm.data.drivelm import QA_CATEGORIES, resolve_image_path
from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError

MOVING_STATUS_OPTIONS = (
    "Going ahead.",
    "Turn right.",
    "Turn left.",
    "Stopped.",
    "Back up.",
    "Reverse parking.",
    "Drive backward.",
)
_STEER = (
    "going straight",
    "slightly steering to the left",
    "steering to the left",
    "slightly steering to the right",
    "steering to the right",
)
_PACE = ("driving slowly", "driving with normal speed", "driving fast", "driving very fast")
BEHAVIOUR_OPTIONS = tuple(f"The ego vehicle is {s}. The ego vehicle is {p}." for s in _STEER for p in _PACE) + (
    "The ego vehicle is going straight. The ego vehicle is not moving.",
)
MCQ_SUFFIX = " Please select the correct answer from the following options:"
LETTERS = "ABCD"
MOVING_STATUS_QUESTION = "What is the moving status of object"
PLANNING_KEYS = ("What actions could the ego vehicle take", "lead to a collision", "safe actions")


def _has_yes_no(answer: str, mode: str) -> bool:
    if mode == "reference":
        lowered = answer.lower()
        return "yes" in lowered or "no" in lowered
    return re.search(r"\b(yes|no)\b", answer, flags=re.IGNORECASE) is not None


def multiple_choice(
    question: str, answer: str, options: tuple[str, ...], rng: random.Random, mode: str, stats: Counter, where: str
) -> tuple[str, str]:
    """The reference conversion: 3 distractors + the answer, shuffled, lettered A-D."""
    others = [option for option in options if option != answer]
    if len(others) == len(options):
        if mode == "reference":
            raise InputError(
                f"answer {answer!r} is not one of the reference's options (the reference script crashes "
                f"here); use mode 'fixed'",
                field=where,
            )
        stats["mcq_answer_not_in_options"] += 1
    choices = rng.sample(others, 3) + [answer]
    rng.shuffle(choices)
    listed = " ".join(f"{letter}. {choice}" for letter, choice in zip(LETTERS, choices))
    return f"{question}{MCQ_SUFFIX} {listed}", LETTERS[choices.index(answer)]


def _frame_selection(content: dict, mode: str) -> dict[str, list[dict]]:
    """extract_data.py's rules for one key frame; returns the kept QAs per category, tagged."""
    qa = copy.deepcopy(content["QA"])
    classes = [info["Visual_description"].split(".")[0] for info in content.get("key_object_infos", {}).values()]
    locations = list(content.get("key_object_infos", {}))
    kept: dict[str, list[dict]] = {category: [] for category in QA_CATEGORIES}
    picked: set[int] = set()

    def keep(category: str, item: dict, tag: int) -> None:
        if mode == "reference":
            item["tag"] = [tag]  # the same object may be kept twice; its tag is the last rule's
            kept[category].append(item)
        elif id(item) not in picked:
            picked.add(id(item))
            kept[category].append({**item, "tag": [tag]})

    perception, prediction = qa.get("perception", []), qa.get("prediction", [])
    for item in perception:
        if mode == "fixed" and MOVING_STATUS_QUESTION.lower() in item["Q"].lower():
            continue  # the moving-status rule's: an MCQ, never a language item
        if all(cls.lower() in item["A"].lower() for cls in classes):
            keep("perception", item, 2)
            break
    for item in perception:
        if MOVING_STATUS_QUESTION.lower() in item["Q"].lower():
            keep("perception", item, 0)
            break
    for item in prediction:
        if all(loc.lower() in item["A"].lower() for loc in locations):
            keep("prediction", item, 3)
            break
    for item in prediction:
        if _has_yes_no(item["A"], mode):
            keep("prediction", item, 0)
            break
    found = set()
    for item in qa.get("planning", []):
        for key in PLANNING_KEYS:
            if key not in found and key.lower() in item["Q"].lower():
                keep("planning", item, 1)
                found.add(key)
        if len(found) == len(PLANNING_KEYS):
            break
    for item in qa.get("behavior", []):
        keep("behavior", item, 0)
    if mode == "reference":  # the reference writes this file and reads it back: aliases become copies
        kept = {category: [copy.deepcopy(item) for item in items] for category, items in kept.items()}
    return kept


def extract_test_format(data: dict, *, mode: str, seed: int, stats: Counter | None = None) -> dict:
    """A DriveLM QA file (scenes -> key_frames) -> the test-format file with tags and MCQs."""
    if mode not in ("reference", "fixed"):
        raise ValueError(f"mode must be 'reference' or 'fixed', not {mode!r}")
    stats = stats if stats is not None else Counter()
    out: dict = {}
    for scene, entry in data.items():
        frames = {}
        for frame, content in entry["key_frames"].items():
            kept = _frame_selection(content, mode)
            for category, items in kept.items():
                for n, item in enumerate(items):
                    where = f"{scene}.key_frames.{frame}.QA.{category}[{n}]"
                    rng = random.Random(f"{seed}:{scene}:{frame}:{category}:{n}")
                    if category == "perception" and MOVING_STATUS_QUESTION.lower() in item["Q"].lower():
                        item["Q"], item["A"] = multiple_choice(
                            item["Q"], item["A"], MOVING_STATUS_OPTIONS, rng, mode, stats, where
                        )
                    elif category == "behavior":
                        item["Q"], item["A"] = multiple_choice(
                            item["Q"], item["A"], BEHAVIOUR_OPTIONS, rng, mode, stats, where
                        )
                    stats[f"tag_{item['tag'][0]}"] += 1
            frames[frame] = {"QA": kept, "image_paths": content["image_paths"]}
            stats["frames"] += 1
        out[scene] = {"key_frames": frames}
    return out


def training_copies(
    data: dict, *, copies: int, seed: int, image_records: dict[str, list[str]], direct: bool = False
) -> list[dict]:
    """Copies of every moving-status and behaviour QA of a (train) file, as LLaMA-format records
    ``<scene>_<frame>_<i>_mcq<k>`` (each with its own seeded shuffle, a letter answer) or, with
    ``direct``, ``..._direct<k>`` (the QA as DriveLM asks it: no options, the answer's text).

    The test format asks these as 4-option questions answered by a letter, which free-text training
    QAs never show; a 7B LLaMA copes, a model trained from scratch does not (issue 8). Scoring each
    option's text instead (evaluation.mcq_answer: likelihood) reads the direct form.
    ``image_records`` maps ``<scene>_<frame>`` to the frame's dataroot-relative image paths.
    """
    stats: Counter = Counter()
    records = []
    for scene, entry in data.items():
        for frame, content in entry["key_frames"].items():
            for i, qa in enumerate(frame_questions(content)):
                if MOVING_STATUS_QUESTION.lower() in qa["Q"].lower():
                    options = MOVING_STATUS_OPTIONS
                elif qa in content["QA"].get("behavior", []):
                    options = BEHAVIOUR_OPTIONS
                else:
                    continue
                for k in range(copies):
                    if direct:
                        suffix, question, answer = f"direct{k}", qa["Q"], qa["A"]
                    else:
                        where = f"{scene}.key_frames.{frame}.QA[{i}]"
                        rng = random.Random(f"{seed}:train-mcq:{scene}:{frame}:{i}:{k}")
                        suffix = f"mcq{k}"
                        question, answer = multiple_choice(qa["Q"], qa["A"], options, rng, "fixed", stats, where)
                    records.append(
                        {
                            "id": f"{scene}_{frame}_{i}_{suffix}",
                            "scene_token": scene,
                            "sample_token": frame,
                            "image": image_records[f"{scene}_{frame}"],
                            "conversations": [
                                {"from": "human", "value": "<image>\n" + question},
                                {"from": "gpt", "value": answer},
                            ],
                        }
                    )
    return records


def frame_questions(content: dict) -> list[dict]:
    """The QAs of a frame in the order every DriveLM tool numbers them."""
    return [qa for category in QA_CATEGORIES for qa in content["QA"].get(category, [])]


def check_test_format(data: dict, *, file) -> bool:
    """A test-format file as the challenge gives it: every QA tagged with a list of 0 (accuracy),
    1 (judge), 2 (language) or 3 (match), and answers either on every QA (a scored split) or on
    none (questions only). Returns whether it carries answers; anything else names the first QA."""
    empty, answered = [], 0
    for scene, entry in data.items():
        for frame, content in entry["key_frames"].items():
            for i, qa in enumerate(frame_questions(content)):
                tag = qa.get("tag")
                if not isinstance(tag, list) or not tag:
                    raise InputError(
                        "question without 'tag': not a test-format file (each QA needs the tag list the "
                        "challenge's files carry)",
                        file=file,
                        field=f"{scene}_{frame}_{i}.tag",
                    )
                if any(isinstance(t, bool) or t not in (0, 1, 2, 3) for t in tag):
                    raise InputError(
                        f"tag {tag} is not a list of 0 / 1 / 2 / 3", file=file, field=f"{scene}_{frame}_{i}.tag"
                    )
                if qa.get("A"):
                    answered += 1
                else:
                    empty.append(f"{scene}_{frame}_{i}")
    if answered and empty:
        raise InputError(
            f"{len(empty)} question(s) without an answer among {answered} with one: either every answer "
            "(scoring) or none (a questions-only file)",
            file=file,
            field=f"{empty[0]}.A",
        )
    return not empty


def to_llama(data: dict, *, image_base, dataroot, file: str | None = None) -> list[dict]:
    """DriveLM (or test-format) file -> LLaMA-format records ``<scene>_<frame>_<i>``.

    Image paths are checked to lie inside the dataroot and written relative to it (the reference
    rewrites ".." to its own "data" folder instead).
    """
    records = []
    for scene, entry in data.items():
        for frame, content in entry["key_frames"].items():
            images = []
            for camera in CAMERAS:
                path = resolve_image_path(
                    content["image_paths"][camera],
                    image_base,
                    dataroot,
                    file=file,
                    field=f"{scene}.key_frames.{frame}.image_paths.{camera}",
                )
                images.append(str(path.relative_to(dataroot.resolve())))
            for i, qa in enumerate(frame_questions(content)):
                record = {
                    "id": f"{scene}_{frame}_{i}",
                    "scene_token": scene,
                    "sample_token": frame,
                    "image": images,
                    "conversations": [
                        {"from": "human", "value": "<image>\n" + qa["Q"]},
                        {"from": "gpt", "value": qa["A"]},
                    ],
                }
                if "tag" in qa:
                    record["tag"] = qa["tag"]
                records.append(record)
    return records
