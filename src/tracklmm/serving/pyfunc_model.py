"""The registered models as MLflow pyfunc (models from code): ``mlflow models serve`` answers
DataFrame rows {scene, frame, question[, tracks]} with {answer, tracks}.

The bundle (the lineage's checkpoints + tokenizer, see runs/registry.py) is the model's ``bundle``
artifact; images, tracker tracks and the CLIP feature cache are read from the checkout the model
was logged from (absolute paths in ``model_config``, see tracklmm.runs.registry.asker_settings):
serve it where the pipeline ran.
"""

from __future__ import annotations

import json
from pathlib import Path

import mlflow
from mlflow.pyfunc import PythonModel

from tracklmm import env
from tracklmm.ask import Asker
from tracklmm.model.checkpoint import inference_device, load_model
from tracklmm.model.tokenizer import load_tokenizer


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
        rows = model_input.to_dict("records") if hasattr(model_input, "to_dict") else list(model_input)
        out = []
        for row in rows:
            sample = self.asker.sample_token(str(row["scene"]), str(row["frame"]))
            result = self.asker.answer(sample, str(row["question"]), track_source=row.get("tracks") or "tracker")
            out.append({"answer": result["answer"], "tracks": json.dumps(result["tracks"])})
        return out


mlflow.models.set_model(TrackLMMModel())
