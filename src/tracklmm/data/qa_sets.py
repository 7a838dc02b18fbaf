"""The drivelm stage: DriveLM fine-tuning and test sets, split by the prepared index.

Writes under ``out_dir``:
- ``train_llama.json``: the fine-tuning set, LLaMA format: every QA of the train scenes
  (``train_set: all``) or their test-format extraction (``test_format``: the questions the test
  asks, MCQs with letter answers, as the challenge's baseline trains), followed by
  ``train_mcq_copies`` multiple-choice copies of each moving-status and behaviour QA (letter answers,
  the test format's; 0 = the plain challenge training set) and ``train_direct_copies`` copies of the
  same QAs as DriveLM asks them (answer text: what option-likelihood scoring reads);
- ``base_llama.json`` (synthetic world with a ``base`` split): the same for the base scenes, the
  tiny base LMM's corpus: scenes fine-tuning never sees, as a real pretrained LMM never saw DriveLM;
- ``{val,test}_questions.json``: test-format files (kept QAs, tags, MCQs) with the ground-truth
  answers when the source has them, the evaluator's questions file;
- ``{val,test}_llama.json``: the same questions in LLaMA format, for inference;
and the ``stats`` file (dvc metrics): counts per split and tag.
A real DriveLM test file (questions only, already in test format) is converted, not re-extracted.
"""

from __future__ import annotations

from collections import Counter

from tracklmm.config import DriveLMSets
from tracklmm.data.drivelm import has_answers
from tracklmm.data.drivelm_format import extract_test_format, to_llama, training_copies
from tracklmm.data.index import load_index
from tracklmm.errors import InputError
from tracklmm.io import write_json
from tracklmm.layout import Upstream, open_outputs


def run_drivelm(drivelm: DriveLMSets, seed: int, upstream: Upstream) -> dict:
    cfg = drivelm
    index = load_index(upstream.index)
    train_file = index.drivelm_file("train", for_training=True)
    questions_file = index.drivelm_file("train")  # the scored splits' questions: every QA, as numbered
    base = index.image_base_for(index.drivelm_train)
    outputs: dict[str, object] = {}
    stats: dict = {
        "synthetic_world": index.synthetic,
        "mode": cfg.mode,
        "dropped_ctag_outside_image": {role: len(items) for role, items in index.dropped.items()},
    }

    def scenes_of(split: str, data: dict) -> dict:
        tokens = index.scene_tokens(split)
        return {token: data[token] for token in tokens if token in data}

    train = scenes_of("train", train_file)
    if not train:
        raise InputError("no DriveLM scene of the train split", file=index.drivelm_train)
    for split in ("train", "base") if "base" in index.splits else ("train",):
        scenes = train if split == "train" else scenes_of("base", train_file)
        records = to_llama(scenes, image_base=base, dataroot=index.dataroot, file=str(index.drivelm_train))
        images = {f"{r['scene_token']}_{r['sample_token']}": r["image"] for r in records}
        if split == "train" and cfg.train_set == "test_format":
            extracted = extract_test_format(scenes, mode=cfg.mode, seed=seed)
            records = to_llama(extracted, image_base=base, dataroot=index.dataroot, file=str(index.drivelm_train))
        mcq = training_copies(scenes, copies=cfg.train_mcq_copies, seed=seed, image_records=images)
        direct = training_copies(scenes, copies=cfg.train_direct_copies, seed=seed, image_records=images, direct=True)
        if not records + mcq + direct:
            raise InputError(
                f"the {split} split's DriveLM scenes leave no QA to train on",
                file=index.drivelm_train,
                field=f"splits.{split}",
            )
        outputs[f"{split}_llama.json"] = records + mcq + direct
        stats[split] = {"scenes": len(scenes), "qas": len(records), "mcq_copies": len(mcq)}
        if direct:
            stats[split]["direct_copies"] = len(direct)

    for split in ("val", "test"):
        if split == "test" and index.drivelm_test is not None:
            questions = index.drivelm_file("test")  # the challenge's test file: maybe questions only
            split_base, source = index.image_base_for(index.drivelm_test), index.drivelm_test
            counts = Counter(
                f"tag_{qa['tag'][0]}"
                for s in questions.values()
                for f in s["key_frames"].values()
                for items in f["QA"].values()
                for qa in items
                if qa.get("tag")
            )
        else:
            subset = scenes_of(split, questions_file)
            if not subset:
                continue
            counts = Counter()
            questions = extract_test_format(subset, mode=cfg.mode, seed=seed, stats=counts)
            split_base, source = base, index.drivelm_train
        if not any(
            items
            for entry in questions.values()
            for frame in entry["key_frames"].values()
            for items in frame["QA"].values()
        ):
            raise InputError(
                f"the {split} split ends up with no question (its frames hold none the test format keeps)",
                file=source,
                field=f"splits.{split}",
            )
        outputs[f"{split}_questions.json"] = questions
        outputs[f"{split}_llama.json"] = to_llama(
            questions, image_base=split_base, dataroot=index.dataroot, file=str(source)
        )
        stats[split] = {
            "scenes": len(questions),
            "qas": len(outputs[f"{split}_llama.json"]),
            "answers": has_answers(questions),
            **dict(sorted(counts.items())),
        }

    with open_outputs("drivelm", drivelm) as outs:
        for name, content in outputs.items():
            write_json(outs["out_dir"] / name, content)
        write_json(outs["stats"], stats, indent=1)
    return stats
