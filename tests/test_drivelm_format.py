"""Test-format extraction and MCQ conversion against the reference rules, LLaMA format, the
drivelm stage on the micro world."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import pytest

from tracklmm import pipeline
from tracklmm.data.drivelm_format import (
    BEHAVIOUR_OPTIONS,
    MOVING_STATUS_OPTIONS,
    extract_test_format,
    multiple_choice,
    to_llama,
    training_copies,
)
from tracklmm.errors import InputError

T1, T2 = "<c1,CAM_BACK,1088.3,497.5>", "<c2,CAM_FRONT,864.2,468.3>"
MCQ = re.compile(
    r"^(?P<q>.*) Please select the correct answer from the following options: "
    r"A\. (?P<A>.*?) B\. (?P<B>.*?) C\. (?P<C>.*?) D\. (?P<D>.*)$"
)


def qa(q, a):
    return {"Q": q, "A": a, "C": None, "con_up": None, "con_down": None, "cluster": None, "layer": None}


def hand_frame():
    """One key frame built so that each rule has a decoy in front of its target."""
    return {
        "key_object_infos": {
            T1: {
                "Category": "Vehicle",
                "Status": "Moving",
                "Visual_description": "Brown SUV.",
                "2d_bbox": [0, 0, 1, 1],
            },
            T2: {
                "Category": "Vehicle",
                "Status": "Moving",
                "Visual_description": "Black sedan.",
                "2d_bbox": [0, 0, 1, 1],
            },
        },
        "QA": {
            "perception": [
                qa(
                    "What are objects to the front of the ego car?",
                    "There is one brown SUV to the front of the ego car.",
                ),
                qa(
                    "What are the important objects in the current scene?",
                    f"There is a brown SUV and a black sedan. The IDs of these objects are {T1} and {T2}.",
                ),
                qa(f"What is the moving status of object {T1}?", "Turn left."),
                qa(f"What is the moving status of object {T2}?", "Going ahead."),
            ],
            "prediction": [
                qa(f"What object would consider {T1} to be most relevant to its decision?", "None."),
                qa(f"Is {T1} a traffic sign or a road barrier?", "No."),
                qa("What object should the ego vehicle notice first?", f"Firstly notice that {T1}."),
                qa("What object should the ego vehicle notice first?", f"Firstly notice that {T1}. Then {T2}."),
            ],
            "planning": [
                qa(f"Is {T1} an object that the ego vehicle should consider in the current scene?", "Yes."),
                qa(f"What actions could the ego vehicle take based on {T1}? Why take this action?", "Keep going."),
                qa("In this scenario, what are safe actions to take for the ego vehicle?", "Keep going."),
                qa(f"What actions taken by the ego vehicle can lead to a collision with {T2}?", "Back up."),
                qa("In this scenario, what are safe actions to take for the ego vehicle?", "A second one."),
            ],
            "behavior": [
                qa(
                    "Predict the behavior of the ego vehicle.",
                    "The ego vehicle is going straight. The ego vehicle is driving fast.",
                )
            ],
        },
        "image_paths": {
            c: f"../nuscenes/samples/{c}/x.jpg"
            for c in ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
        },
    }


def _extract(mode, seed=0):
    return extract_test_format({"scene": {"key_frames": {"frame": hand_frame()}}}, mode=mode, seed=seed)["scene"][
        "key_frames"
    ]["frame"]["QA"]


def _options(question):
    match = MCQ.match(question)
    assert match, question
    return match, [match.group(letter) for letter in "ABCD"]


@pytest.mark.parametrize("mode", ["fixed", "reference"])
def test_selection_and_tags_follow_the_reference(mode):
    kept = _extract(mode)
    perception = kept["perception"]
    assert [q["tag"] for q in perception] == [[2], [0]]
    assert perception[0]["Q"] == "What are the important objects in the current scene?"  # first with every class
    status, options = _options(perception[1]["Q"])
    assert status.group("q") == f"What is the moving status of object {T1}?"  # the first moving-status QA only
    assert options[LETTER_INDEX[perception[1]["A"]]] == "Turn left."
    assert len(set(options)) == 4 and set(options) <= set(MOVING_STATUS_OPTIONS)

    prediction = kept["prediction"]
    assert prediction[0]["tag"] == [3] and prediction[0]["A"] == f"Firstly notice that {T1}. Then {T2}."
    # The yes/no rule: the reference's substring test takes "None." ("no" in "none"), the word test "No.".
    expected = "None." if mode == "reference" else "No."
    assert prediction[1]["tag"] == [0] and prediction[1]["A"] == expected

    planning = kept["planning"]
    assert [q["A"] for q in planning] == ["Keep going.", "Keep going.", "Back up."]
    assert all(q["tag"] == [1] for q in planning)

    (behaviour,) = kept["behavior"]
    match, options = _options(behaviour["Q"])
    assert match.group("q") == "Predict the behavior of the ego vehicle." and behaviour["tag"] == [0]
    assert (
        options[LETTER_INDEX[behaviour["A"]]] == "The ego vehicle is going straight. The ego vehicle is driving fast."
    )
    assert set(options) <= set(BEHAVIOUR_OPTIONS)


LETTER_INDEX = {letter: i for i, letter in enumerate("ABCD")}


def test_shuffling_is_seeded():
    assert _extract("fixed", seed=1) == _extract("fixed", seed=1)
    letters = {_extract("fixed", seed=s)["behavior"][0]["A"] for s in range(12)}
    assert len(letters) > 1  # the correct letter moves with the seed


def test_reference_sets():
    assert len(BEHAVIOUR_OPTIONS) == 21 and len(set(BEHAVIOUR_OPTIONS)) == 21
    assert MOVING_STATUS_OPTIONS[-1] == "Drive backward." and len(MOVING_STATUS_OPTIONS) == 7


def test_answer_outside_the_options():
    import random

    stats = Counter()
    question, letter = multiple_choice(
        "Q?", "Spin around.", MOVING_STATUS_OPTIONS, random.Random(0), "fixed", stats, "x"
    )
    _, options = _options(question)
    assert options[LETTER_INDEX[letter]] == "Spin around." and stats["mcq_answer_not_in_options"] == 1
    with pytest.raises(InputError, match="not one of the reference's options"):
        multiple_choice("Q?", "Spin around.", MOVING_STATUS_OPTIONS, random.Random(0), "reference", Counter(), "x")


def test_training_copies_letter_and_direct():
    """MCQ copies answer by letter, each its own shuffle; direct copies are the QA as asked, answered
    by its text: the moving-status QAs and the behaviour QA only, ``copies`` of each."""
    data = {"scene": {"key_frames": {"frame": hand_frame()}}}
    images = {"scene_frame": ["samples/CAM_FRONT/x.jpg"]}
    mcq = training_copies(data, copies=3, seed=0, image_records=images)
    direct = training_copies(data, copies=2, seed=0, image_records=images, direct=True)
    asked = {r["conversations"][0]["value"]: r["conversations"][1]["value"] for r in direct}
    assert asked == {
        f"<image>\nWhat is the moving status of object {T1}?": "Turn left.",
        f"<image>\nWhat is the moving status of object {T2}?": "Going ahead.",
        "<image>\nPredict the behavior of the ego vehicle.": (
            "The ego vehicle is going straight. The ego vehicle is driving fast."
        ),
    }
    assert len(direct) == 2 * 3 and len(mcq) == 3 * 3
    assert [r["id"] for r in direct][:2] == ["scene_frame_2_direct0", "scene_frame_2_direct1"]  # QA 2, copies 0, 1
    assert all(r["conversations"][1]["value"] in "ABCD" for r in mcq)
    assert all(MCQ.match(r["conversations"][0]["value"].removeprefix("<image>\n")) for r in mcq)
    assert not any("options" in question for question in asked)
    assert all(r["image"] == images["scene_frame"] for r in mcq + direct)


def test_llama_format_ids_order_and_images(tmp_path):
    root = tmp_path / "nuscenes"
    for camera in hand_frame()["image_paths"]:
        (root / "samples" / camera).mkdir(parents=True)
    base = tmp_path / "drivelm"
    base.mkdir()
    frame = hand_frame()
    records = to_llama({"scene": {"key_frames": {"frame": frame}}}, image_base=base, dataroot=root)
    flat = frame["QA"]["perception"] + frame["QA"]["prediction"] + frame["QA"]["planning"] + frame["QA"]["behavior"]
    assert [r["id"] for r in records] == [f"scene_frame_{i}" for i in range(len(flat))]
    assert [r["conversations"][0]["value"] for r in records] == ["<image>\n" + q["Q"] for q in flat]
    assert [r["conversations"][1]["value"] for r in records] == [q["A"] for q in flat]
    assert records[0]["image"][0] == "samples/CAM_FRONT/x.jpg" and len(records[0]["image"]) == 6


def test_drivelm_stage_on_the_micro_world(micro_params, micro_world, micro_index, tmp_path):
    params = micro_params.model_copy(
        update={
            "drivelm": micro_params.drivelm.model_copy(
                update={
                    "out_dir": str(tmp_path / "drivelm"),
                    "stats": str(tmp_path / "drivelm_stats.json"),
                    "train_mcq_copies": 2,
                    "train_direct_copies": 3,
                }
            )
        }
    )
    stats = pipeline.call("drivelm", params)
    assert json.loads((tmp_path / "drivelm_stats.json").read_text()) == stats
    out = tmp_path / "drivelm"
    train = json.loads((out / "train_llama.json").read_text())
    train_scenes = set(micro_index["splits"]["train"]["scene_tokens"])
    assert {r["scene_token"] for r in train} == train_scenes
    # test_format (the default): the train scenes' test-format QAs, then the MCQ copies with letter
    # answers, then the direct copies (the QA as asked, its answer's text)
    assert params.drivelm.train_set == "test_format"
    mcq = [r for r in train if "_mcq" in r["id"]]
    direct = [r for r in train if "_direct" in r["id"]]
    assert len(train) - len(mcq) - len(direct) == stats["train"]["qas"]
    assert len(mcq) == stats["train"]["mcq_copies"] > 0 and len(direct) == stats["train"]["direct_copies"]
    assert train[-len(mcq) - len(direct) :] == mcq + direct
    assert all(r["conversations"][1]["value"] in ("A", "B", "C", "D") for r in mcq)
    first = [r for r in mcq if r["id"].rsplit("_mcq", 1)[0] == mcq[0]["id"].rsplit("_mcq", 1)[0]]
    assert len(first) == 2 and len({r["conversations"][0]["value"] for r in first}) > 1  # own shuffles
    assert len(direct) == len(mcq) // 2 * 3  # the same QAs, 3 copies each
    assert not any("Please select" in r["conversations"][0]["value"] for r in direct)
    assert all(r["conversations"][1]["value"] not in ("A", "B", "C", "D") for r in direct)
    assert len({r["id"] for r in train}) == len(train)
    base = json.loads((out / "base_llama.json").read_text())
    assert {r["scene_token"] for r in base} == set(micro_index["splits"]["base"]["scene_tokens"])
    for split in ("val", "test"):
        questions = json.loads((out / f"{split}_questions.json").read_text())
        assert set(questions) == set(micro_index["splits"][split]["scene_tokens"])
        llama = json.loads((out / f"{split}_llama.json").read_text())
        assert all(r["tag"][0] in (0, 1, 2, 3) for r in llama)
        assert stats[split]["tag_2"] == stats[split]["frames"]  # every frame has its language QA
        for frame in (f for s in questions.values() for f in s["key_frames"].values()):
            assert len(frame["QA"]["behavior"]) == 1 and frame["QA"]["behavior"][0]["A"] in "ABCD"
    again = tmp_path / "again"
    pipeline.call(
        "drivelm", params.model_copy(update={"drivelm": params.drivelm.model_copy(update={"out_dir": str(again)})})
    )
    assert (again / "val_questions.json").read_bytes() == (out / "val_questions.json").read_bytes()


# ---------------------------------------------------------- against DriveLM's own scripts' outputs
REFERENCE = Path(__file__).parent / "data" / "drivelm_reference"


def _unmcq(item: dict) -> tuple[str, str]:
    """(question, answer) as they were before the multiple-choice conversion."""
    found = MCQ.match(item["Q"])
    return (found["q"], found[item["A"]]) if found else (item["Q"], item["A"])


def test_reference_mode_keeps_what_the_reference_extraction_keeps():
    """extract_data.py's output on the same file, QA for QA: the same kept QAs in the same order
    with the same tags (a QA two rules take appears twice, with the second rule's tag, and each
    copy becomes a multiple-choice question of its own)."""
    reference = json.loads((REFERENCE / "extract_data_test.json").read_text())
    ours = extract_test_format(json.loads((REFERENCE / "train.json").read_text()), mode="reference", seed=0)
    assert list(ours) == list(reference)
    doubled = 0
    for scene, entry in reference.items():
        assert list(ours[scene]["key_frames"]) == list(entry["key_frames"])
        for frame, content in entry["key_frames"].items():
            for category, items in content["QA"].items():
                mine = ours[scene]["key_frames"][frame]["QA"][category]
                assert [_unmcq(item) for item in mine] == [(item["Q"], item["A"]) for item in items], category
                assert [item["tag"] for item in mine] == [item["tag"] for item in items], category
                doubled += len(items) - len({(item["Q"], item["A"]) for item in items})
    assert doubled >= 3  # the double-picked moving-status QA, the aliased prediction, a planning QA


def test_the_submission_is_the_one_drivelm_s_route_writes(tmp_path):
    """Our route (extraction, LLaMA format, predictions, the wrapper) on the file the reference
    route ran on: the same top-level keys, the same ids in the same order, each question the
    reference's up to its options (which the reference shuffles unseeded) with "<image>\\n" kept,
    the same keys in each entry, the correct option among ours."""
    from tracklmm.data.drivelm import load_drivelm
    from tracklmm.evaluation.files import check_predictions_cover, predictions_of, submission
    from tracklmm.inputs.examples import drivelm_examples

    reference = json.loads((REFERENCE / "prepare_submission.json").read_text())
    (tmp_path / "drivelm").mkdir()
    train = tmp_path / "drivelm" / "train.json"
    train.write_text((REFERENCE / "train.json").read_text())
    questions = extract_test_format(load_drivelm(train), mode="reference", seed=0)
    records = to_llama(questions, image_base=tmp_path / "drivelm", dataroot=tmp_path / "nuscenes", file=str(train))
    (tmp_path / "llama.json").write_text(json.dumps(records))
    examples = drivelm_examples(tmp_path / "llama.json")  # what the evaluation stage answers
    predictions = predictions_of(examples, ["ANSWER-" + e.qa_id for e in examples])
    check_predictions_cover(questions, predictions, file=train)
    wrapper = {"method": "", "team": "", "authors": [""], "email": "", "institution": "", "country": ""}
    ours = submission(wrapper, "", predictions)
    assert list(ours) == list(reference)
    assert {k: v for k, v in ours.items() if k != "results"} == {k: v for k, v in reference.items() if k != "results"}
    assert [e["id"] for e in ours["results"]] == [e["id"] for e in reference["results"]]
    assert all(list(e) == ["id", "question", "answer"] for e in ours["results"])
    for mine, theirs in zip(ours["results"], reference["results"]):
        assert mine["question"].startswith("<image>\n") and mine["answer"] == theirs["answer"]
        head = theirs["question"].split(" Please select the correct answer")[0]
        assert mine["question"].split(" Please select the correct answer")[0] == head, mine["id"]


def test_fixed_mode_never_scores_a_multiple_choice_letter_as_language():
    """The frame without key objects: the class-word rule would take its first perception QA, the
    moving-status one; in fixed mode that QA is the moving-status rule's alone (an MCQ, tag 0)."""
    ours = extract_test_format(json.loads((REFERENCE / "train.json").read_text()), mode="fixed", seed=0)
    items = [
        item
        for entry in ours.values()
        for frame in entry["key_frames"].values()
        for kept in frame["QA"].values()
        for item in kept
    ]
    assert items and all(item["tag"] == [0] for item in items if MCQ.match(item["Q"]))
    assert len({id(item) for item in items}) == len(items) and sum(item["tag"] == [2] for item in items) >= 1
