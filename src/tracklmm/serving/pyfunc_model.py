"""The registered models as MLflow pyfunc (models from code): ``mlflow models serve`` answers
DataFrame rows {scene, frame, question[, tracks]} with {answer, tracks}.

The bundle (the lineage's checkpoints + tokenizer, see runs/registry.py) is the model's ``bundle``
artifact; images, tracker tracks and the CLIP feature cache are read from the checkout the model
was logged from (absolute paths in ``model_config``, see tracklmm.runs.registry.asker_settings):
serve it where the pipeline ran.

A request is checked before any work (rows, columns, types, sizes: one 400 reply naming the row
and the field, never a stack trace) and bounded in time: the work stops when the server's
request time limit runs out, so a request the server gave up on does not keep a core busy.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import mlflow
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE
from mlflow.pyfunc import PythonModel

from tracklmm import env
from tracklmm.ask import Asker
from tracklmm.errors import InputError
from tracklmm.model.checkpoint import inference_device, load_model
from tracklmm.model.tokenizer import load_tokenizer

MAX_ROWS = 32  # a request's questions (each one a generation: ~0.1-1 s on a CPU)
MAX_QUESTION_CHARS = 2000  # DriveLM questions are a sentence or two
COLUMNS = {"scene": (str, int), "frame": (str, int), "question": (str,), "tracks": (str, type(None))}
TRACK_SOURCES = ("tracker", "gt")


def bad_request(message: str) -> MlflowException:
    """A 400 reply whose body is the message alone (MLflow adds a stack trace only if given one)."""
    return MlflowException(message, error_code=INVALID_PARAMETER_VALUE)


def check_rows(rows: list) -> list[dict]:
    """The request's rows, each {scene, frame, question[, tracks]} of the right types and sizes."""
    if not rows:
        raise bad_request("no rows: send dataframe_records [{scene, frame, question[, tracks]}]")
    if len(rows) > MAX_ROWS:
        raise bad_request(f"{len(rows)} rows: at most {MAX_ROWS} questions a request")
    checked = []
    for n, row in enumerate(rows):
        if not isinstance(row, dict):
            raise bad_request(f"row {n}: not a record {{scene, frame, question}}")
        unknown = sorted(set(row) - set(COLUMNS))
        if unknown:
            raise bad_request(f"row {n}: unknown column(s) {unknown}; the columns are {sorted(COLUMNS)}")
        for column, kinds in COLUMNS.items():
            value = row.get(column)
            if column != "tracks" and value is None:
                raise bad_request(f"row {n}: {column} is missing")
            if isinstance(value, bool) or not isinstance(value, kinds):
                raise bad_request(f"row {n}: {column} must be {' or '.join(k.__name__ for k in kinds)}")
        if not row["question"].strip() or len(row["question"]) > MAX_QUESTION_CHARS:
            raise bad_request(f"row {n}: question must be 1 to {MAX_QUESTION_CHARS} characters")
        if row.get("tracks") not in (None, *TRACK_SOURCES):
            raise bad_request(f"row {n}: tracks must be one of {TRACK_SOURCES}")
        checked.append({**row, "tracks": row.get("tracks") or "tracker"})
    return checked


def request_time_limit() -> float:
    """The server's own limit on a request (the serve command's ``--timeout`` option, default 60 s)."""
    try:
        return max(1.0, float(os.environ.get("MLFLOW_SCORING_SERVER_REQUEST_TIMEOUT", "60")))
    except ValueError:
        return 60.0


class TrackLMMModel(PythonModel):
    def load_context(self, context) -> None:
        env.configure()
        bundle = Path(context.artifacts["bundle"])
        device, dtype = inference_device()
        self.asker = Asker(
            load_model(bundle / "checkpoint", device=device, dtype=dtype),
            load_tokenizer(bundle / "tokenizer"),
            context.model_config,
        )

    def predict(self, context, model_input, params=None):
        deadline = time.monotonic() + request_time_limit()
        rows = model_input.to_dict("records") if hasattr(model_input, "to_dict") else list(model_input)
        rows = [
            {k: v for k, v in row.items() if v == v} if isinstance(row, dict) else row for row in rows
        ]  # NaN: absent
        out = []
        for n, row in enumerate(check_rows(rows)):
            left = deadline - time.monotonic()
            if left <= 0:
                raise bad_request(f"the request's time limit ran out after {n} of {len(rows)} rows")
            try:
                sample = self.asker.sample_token(str(row["scene"]), str(row["frame"]))
                result = self.asker.answer(sample, row["question"], track_source=row["tracks"], max_time=left)
            except InputError as err:
                raise bad_request(f"row {n}: {err.render()}") from None
            out.append({"answer": result["answer"], "tracks": json.dumps(result["tracks"])})
        return out


mlflow.models.set_model(TrackLMMModel())
