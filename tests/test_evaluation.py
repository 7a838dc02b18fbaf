"""The DriveLM metric: hand-computed parity cases, the paper's finals, judges, bad input."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from tracklmm.errors import InputError
from tracklmm.evaluation.judges import EmbeddingJudge, NoJudge, OpenAIJudge, parse_score, reference_prompt
from tracklmm.evaluation.language import language_scores, language_term
from tracklmm.evaluation.metric import evaluate, final_score, match_result

T1, T2 = "<c1,CAM_BACK,1088.3,497.5>", "<c2,CAM_FRONT,864.2,468.3>"


class FixedJudge:
    """A judge with known scores, to check the routing arithmetic."""

    backend, model, available, stand_in = "fixed", "fixed", True, True

    def __init__(self, value=50.0):
        self.value, self.seen = value, []

    def score_many(self, pairs):
        self.seen.extend(pairs)
        return [self.value] * len(pairs)


def qa(q, a, tag):
    return {"Q": q, "A": a, "tag": [tag]}


def questions_file(frames: dict) -> dict:
    from tracklmm.data.geometry import CAMERAS

    images = {camera: f"../nuscenes/samples/{camera}/x.jpg" for camera in CAMERAS}
    return {
        "scene": {
            "key_frames": {
                name: {"QA": {"perception": p, "prediction": [], "planning": [], "behavior": []}, "image_paths": images}
                for name, p in frames.items()
            }
        }
    }


def test_graph_filter_drops_questions_about_unmatched_objects():
    questions = questions_file(
        {
            "f": [
                qa("What are the important objects?", f"There are {T1} and {T2}.", 2),
                qa(f"What is the moving status of object {T1}?", "A", 0),
                qa(f"What is the moving status of object {T2}?", "B", 0),
                qa("Predict the behavior of the ego vehicle.", "C", 0),
            ]
        }
    )
    # QA 0's prediction finds T1 (within 16 px) but places T2 40 px off: T2's question is dropped.
    predictions = {
        "scene_f_0": "<c1,CAM_BACK,1090.0,500.0> and <c2,CAM_FRONT,904.2,468.3>",
        "scene_f_1": "A",
        "scene_f_2": "B",
        "scene_f_3": "D",
    }
    result = evaluate(questions, predictions, judge=NoJudge())
    assert result["counts"]["dropped_by_graph"] == 1 and result["counts"]["tag_0"] == 2
    assert result["accuracy"] == 0.5  # "A" right, "D" wrong; "B" (right) was dropped, not scored


def test_match_greedy_order_threshold_and_odd_counts():
    matched, f1 = match_result("1.0 1.0 30.0 30.0", "2.0 2.0 20.0 20.0")
    assert matched == [[2.0, 2.0]]  # (30, 30) is 20 px from (20, 20): over 16, a false positive
    assert f1 == pytest.approx(2 * 0.5 * 0.5 / (1.0 + 1e-8), abs=1e-6)
    # Greedy in prediction order: (5, 5) takes (1, 1), its nearest GT, although the later exact
    # prediction (1, 1) needed it; that one is then 22 px from the last GT: a false positive.
    matched, f1 = match_result("5.0 5.0 1.0 1.0", "1.0 1.0 12.0 12.0")
    assert matched == [[1.0, 1.0]] and f1 == pytest.approx(0.5, abs=1e-6)
    matched, f1 = match_result("1.0 1.0 7.5", "1.0 1.0")  # odd prediction count: trimmed (reference too)
    assert matched == [[1.0, 1.0]] and f1 == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(InputError, match="odd count"):
        match_result("1.0 1.0", "1.0 1.0 3.0", trim_gt=False)
    assert match_result("1.0 1.0", "1.0 1.0 3.0", trim_gt=True)[1] == pytest.approx(1.0, abs=1e-6)


def test_language_scores_equal_pycocoevalcap_called_directly():
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    answers = ["The ego vehicle should keep going.", "There is a red car ahead.", "Stop now, please!"]
    references = ["The ego vehicle should keep going at the same speed.", "There is a red car to the front.", "Stop."]
    ours = language_scores(answers, references)
    tok = PTBTokenizer()
    res = tok.tokenize({str(i): [{"caption": a}] for i, a in enumerate(answers)})
    gts = tok.tokenize({str(i): [{"caption": r}] for i, r in enumerate(references)})
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    assert [ours[f"Bleu_{n}"] for n in range(1, 5)] == pytest.approx(bleu)
    assert ours["ROUGE_L"] == pytest.approx(Rouge().compute_score(gts, res)[0])
    assert ours["CIDEr"] == pytest.approx(Cider().compute_score(gts, res)[0])
    assert ours["tokenizer"] == "ptb"


PAPER = {  # Table 1 of the paper: accuracy, ChatGPT, BLEU-1..4, ROUGE-L, CIDEr, Match -> final
    "val DriveLM": (0.454, 55.272, (0.680, 0.625, 0.566, 0.512), 0.672, 0.006, 33.750, 0.464),
    "val video": (0.667, 56.000, (0.670, 0.606, 0.542, 0.485), 0.676, 0.014, 39.250, 0.519),
    "val ours": (0.818, 67.090, (0.730, 0.670, 0.610, 0.552), 0.734, 0.140, 43.500, 0.611),
    "test DriveLM": (0.501, 51.396, (0.614, 0.559, 0.506, 0.455), 0.658, 0.033, 17.883, 0.421),
    "test video": (0.523, 55.352, (0.706, 0.642, 0.581, 0.522), 0.701, 0.040, 29.074, 0.472),
    "test ours": (0.596, 58.438, (0.724, 0.658, 0.593, 0.531), 0.721, 0.044, 35.730, 0.515),
}


@pytest.mark.parametrize("row", sorted(PAPER))
def test_paper_finals_recompute(row):
    acc, judge, bleu, rouge, cider, match, final = PAPER[row]
    language = language_term(
        {"Bleu_1": bleu[0], "Bleu_2": bleu[1], "Bleu_3": bleu[2], "Bleu_4": bleu[3], "ROUGE_L": rouge, "CIDEr": cider}
    )
    score = final_score({"judge": judge, "language": language, "match": match, "accuracy": acc}, "nuscenes")
    assert score["score"] == pytest.approx(final, abs=0.0015) and not score["partial"]


def test_paper_carla_final_is_consistent():
    """The CARLA table gives BLEU-1 only: 0.751 implies a mean BLEU-1..4 between a plausible
    BLEU-4 and the reported BLEU-1 (0.753), with the 3-term formula."""
    acc, judge, bleu1, rouge, cider, final = 0.917, 77.972, 0.753, 0.736, 1.617, 0.751
    implied = (final - 0.5 * judge / 100 - 0.25 * acc) / 0.25
    mean_bleu = 3 * (implied - rouge / 3 - cider / 30)
    assert 0.55 < mean_bleu < bleu1
    score = final_score({"judge": judge, "language": implied, "accuracy": acc}, "carla")
    assert score["score"] == pytest.approx(final) and score["weights"] == {
        "judge": 0.5,
        "language": 0.25,
        "accuracy": 0.25,
    }


def test_judge_none_is_partial_and_labelled():
    questions = questions_file({"f": [qa("q0", "The answer.", 2), qa("What actions?", "Keep going.", 1)]})
    result = evaluate(questions, {"scene_f_0": "The answer.", "scene_f_1": "Keep going."}, judge=NoJudge())
    assert result["final"]["partial"] and "judge" in result["final"]["missing"]
    assert result["judge"]["backend"] == "none" and result["comparable_to_leaderboard"] is False
    fixed = evaluate(questions, {"scene_f_0": "The answer.", "scene_f_1": "Keep going."}, judge=FixedJudge(80.0))
    assert fixed["judge"]["score"] == 80.0 and fixed["judge"]["stand_in"] is True


def test_embedding_judge_is_offline_and_ordered():
    judge = EmbeddingJudge()
    same, near, far = judge.score_many(
        [
            ("Keep going at the same speed.", "Keep going at the same speed."),
            ("Keep going.", "Keep going at the same speed."),
            ("A red bus.", "Keep going at the same speed."),
        ]
    )
    assert same == pytest.approx(100.0, abs=0.01) and far < near < same


def test_parse_score():
    assert parse_score("78") == 78.0 and parse_score("Score: 62/100") == 62.0
    assert parse_score("I'd say 150, no, 41") == 41.0 and parse_score("excellent") is None
    assert reference_prompt("mine", "truth").endswith("This is the correct answer: truthThis is my answer: mine")


class FakeChat(BaseHTTPRequestHandler):
    """A chat-completions endpoint that misbehaves on purpose, keyed by the answer text."""

    calls: dict[str, int] = {}
    limited: set[str] = set()  # answers whose first request gets 429 Too Many Requests

    def log_message(self, *args):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        prompt = body["messages"][1]["content"]
        answer = prompt.rsplit("This is my answer: ", 1)[1]
        FakeChat.calls[answer] = FakeChat.calls.get(answer, 0) + 1
        n = FakeChat.calls[answer]
        if (answer == "flaky" or answer in FakeChat.limited) and n == 1:
            self.send_response(429 if answer in FakeChat.limited else 500)
            self.end_headers()
            return
        if answer == "slow" and n == 1:
            import time

            time.sleep(1.5)
        reply = {"garbage": "no idea", "flaky": "70", "slow": "55"}.get(answer, "88")
        payload = json.dumps({"choices": [{"message": {"content": reply}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)


class QuietServer(ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        pass  # the client gave up on a slow reply on purpose


@pytest.fixture()
def fake_endpoint():
    server = QuietServer(("127.0.0.1", 0), FakeChat)
    assert server.server_address[0] == "127.0.0.1"
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    FakeChat.calls = {}
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


def test_openai_judge_against_a_local_endpoint(fake_endpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_KEY", "sk-test-not-logged")
    judge = OpenAIJudge(
        base_url=fake_endpoint,
        model="gpt-3.5-turbo",
        api_key_env="FAKE_KEY",
        cache=tmp_path / "cache.sqlite",
        timeout_s=0.5,
        retries=2,
        backoff_s=0.01,
        concurrency=2,
    )
    scores = judge.score_many([("good", "truth"), ("garbage", "truth"), ("flaky", "truth"), ("slow", "truth")])
    assert scores == [88.0, None, 70.0, 55.0]  # garbage never parses: a counted failure, not a crash
    assert FakeChat.calls["garbage"] == 3 and FakeChat.calls["flaky"] == 2 and FakeChat.calls["slow"] >= 2
    again = OpenAIJudge(
        base_url=fake_endpoint,
        model="gpt-3.5-turbo",
        api_key_env="FAKE_KEY",
        cache=tmp_path / "cache.sqlite",
        retries=0,
    )
    assert again.score_many([("good", "truth"), ("flaky", "truth"), ("slow", "truth")]) == [88.0, 70.0, 55.0]
    assert again.requests == 0  # all from the cache


def _files(tmp_path, predictions, questions=None):
    questions = questions or questions_file({"f": [qa("q0", "A.", 2), qa("q1", "B", 0)]})
    (tmp_path / "q.json").write_text(json.dumps(questions))
    (tmp_path / "p.json").write_text(json.dumps(predictions))
    return [
        "--predictions",
        str(tmp_path / "p.json"),
        "--questions",
        str(tmp_path / "q.json"),
        "--out",
        str(tmp_path / "m.json"),
    ]


@pytest.mark.parametrize(
    "predictions, field",
    [
        ([{"id": "scene_f_0", "answer": "A."}], "scene_f_1"),
        ([{"id": "scene_f_0", "answer": "A."}, {"id": "scene_f_0", "answer": "x"}], "scene_f_0"),
        ([{"id": "scene_f_0", "answer": "A."}, {"id": "scene_f_1", "answer": 3}], "scene_f_1.answer"),
    ],
)
def test_cli_bad_predictions(tmp_path, capsys, predictions, field):
    from tracklmm.evaluation.__main__ import main

    assert main(_files(tmp_path, predictions)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and "p.json" in err[0]
    assert not (tmp_path / "m.json").exists()


def test_cli_questions_without_tags(tmp_path, capsys):
    from tracklmm.evaluation.__main__ import main

    untagged = questions_file({"f": [{"Q": "q0", "A": "A."}]})
    args = _files(tmp_path, [{"id": "scene_f_0", "answer": "A."}], untagged)
    assert main(args) == 2 and "tag" in capsys.readouterr().err and not (tmp_path / "m.json").exists()


def test_cli_writes_metrics(tmp_path):
    from tracklmm.evaluation.__main__ import main

    args = _files(tmp_path, [{"id": "scene_f_0", "answer": "A."}, {"id": "scene_f_1", "answer": "B"}])
    assert main(args + ["--mode", "fixed"]) == 0
    result = json.loads((tmp_path / "m.json").read_text())
    assert result["accuracy"] == 1.0 and result["mode"] == "fixed" and result["final"]["partial"]
    assert result["language"]["n"] == 1 and result["accuracy_mcq_tolerant"] == 1.0


# ----------------------------------------------------------------- line separators in the answers
SEPARATORS = ["\r", "\n", "\r\n", "\x0b", "\x0c", "\x85", "\u2028", "\u2029", "\x1c", "\x1d", "\x1e"]


def _reference_language(answers: list[str], references: list[str]) -> dict:
    """The challenge evaluator's way: the PTB tokenizer over the references and over the answers in
    two separate calls (language_evaluation's eval.py), then pycocoevalcap's scorers."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    tokenizer = PTBTokenizer()
    gts = tokenizer.tokenize({str(i): [{"caption": r}] for i, r in enumerate(references)})
    res = tokenizer.tokenize({str(i): [{"caption": a}] for i, a in enumerate(answers)})
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    rouge, _ = Rouge().compute_score(gts, res)
    cider, _ = Cider().compute_score(gts, res)
    return {"Bleu_1": bleu[0], "Bleu_4": bleu[3], "ROUGE_L": float(rouge), "CIDEr": float(cider)}


JAVA = pytest.mark.skipif(__import__("shutil").which("java") is None, reason="the PTB tokenizer needs Java")


@JAVA
def test_a_line_separator_inside_an_answer_shifts_nothing():
    """One CR inside one otherwise correct answer of an all-correct file scores as a space would."""
    references = ["There is a white car.", "The car is moving.", "Two pedestrians wait.", "It is stopped."]
    with_cr = language_scores(["There is a\rwhite car.", *references[1:]], references)
    with_space = language_scores(["There is a white car.", *references[1:]], references)
    assert with_cr["CIDEr"] == pytest.approx(with_space["CIDEr"]) and with_cr["CIDEr"] > 5


@JAVA
@settings(max_examples=4, deadline=None, phases=[Phase.explicit, Phase.generate])  # a Java call each
@given(
    st.lists(
        st.tuples(
            st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=30),
            st.sampled_from(SEPARATORS),
            st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=0, max_size=30),
        ),
        min_size=3,
        max_size=12,
    )
)
def test_property_our_language_scores_are_the_references_on_one_line_text(items):
    """Random unicode answers with line separators inside: our scores equal the reference's way of
    computing them on the same text with every separator made a space."""
    from tracklmm.evaluation.language import one_line

    answers = [f"{head}{sep}{tail} car" for head, sep, tail in items]  # " car": never empty once tokenized
    references = [f"the car {tail}{sep}{head}" for head, sep, tail in items]
    ours = language_scores(answers, references)
    reference = _reference_language([one_line(a) for a in answers], [one_line(r) for r in references])
    for key, value in reference.items():
        assert ours[key] == pytest.approx(value, abs=1e-9), key


# ------------------------------------------------------------------------ a judge that failed
class FailingJudge(FixedJudge):
    """Answers some calls, fails the rest (None after its retries), as a broken endpoint does."""

    backend, model, stand_in = "openai", "gpt-3.5-turbo", False
    last_error = "URLError: <urlopen error [Errno 111] Connection refused>"

    def __init__(self, answered: int = 0):
        super().__init__(100.0)
        self.answered = answered

    def score_many(self, pairs):
        scores = [100.0 if n < self.answered else None for n in range(len(pairs))]
        self.answered = max(0, self.answered - len(pairs))
        return scores


def _judged_questions():
    return questions_file(
        {
            "f": [
                qa("What are the important objects?", f"There is {T1}.", 3),
                qa("What actions could the ego vehicle take?", "Keep going.", 1),
            ]
        }
    )


def test_a_failing_judge_fails_the_evaluation_naming_it():
    from tracklmm.errors import StageFailure

    predictions = {"scene_f_0": f"There is {T1}.", "scene_f_1": "Keep going."}
    with pytest.raises(
        StageFailure, match=r"the openai judge \(gpt-3.5-turbo\) failed 2 of 2 calls .*Connection refused"
    ):
        evaluate(_judged_questions(), predictions, judge=FailingJudge())


def test_a_failing_judge_marked_missing_is_never_a_zero():
    """Match F1 100 with every judge call failed: not Match (100 + 0) / 2, no final score, not
    comparable; one call of two failing is just as missing."""
    predictions = {"scene_f_0": f"There is {T1}.", "scene_f_1": "Keep going."}
    for answered in (0, 1):
        result = evaluate(_judged_questions(), predictions, judge=FailingJudge(answered), judge_failures="missing")
        assert result["match"]["f1_mean"] == pytest.approx(100.0) and result["match"]["score"] is None
        assert result["judge"]["score"] is None and result["judge"]["failures"] == 2 - answered
        assert result["judge"]["calls"] == 2 and result["final"]["score"] is None and result["final"]["ci95"] is None
        assert result["comparable_to_leaderboard"] is False and "failed" in result["final"]["reason"]


def test_an_odd_coordinate_count_in_a_question_is_named_as_the_questions():
    questions = questions_file(
        {"f": [qa("What are the important objects?", f"There is {T1}.", 3), qa("Is 1.0, 2.0, 3.0 free?", "Yes.", 0)]}
    )
    with pytest.raises(InputError, match="odd count of coordinates in the question"):
        evaluate(questions, {"scene_f_0": f"There is {T1}.", "scene_f_1": "Yes."}, judge=NoJudge(), mode="reference")
