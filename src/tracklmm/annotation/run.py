"""The annotation stage: pretraining QAs for the configured splits, plus a stats file."""

from __future__ import annotations

from tracklmm.annotation.generate import annotate
from tracklmm.config import Annotation
from tracklmm.data.index import load_index
from tracklmm.io import write_json
from tracklmm.layout import Upstream, open_outputs


def run_annotation(annotation: Annotation, upstream: Upstream, *, progress: bool = True) -> dict:
    cfg = annotation
    index = load_index(upstream.index)
    nusc = index.open_nuscenes()
    scenes = [token for split in cfg.splits for token in index.scene_tokens(split)]
    with open_outputs("annotation", annotation) as outs:
        records, counts = annotate(nusc, scenes, cfg, cfg.workers, progress)
        stats = {
            "synthetic_world": index.synthetic,
            "samples": counts.pop("samples", 0),
            "qas": sum(len(r["qa"]) for r in records),
            "objects": sum(len(r["objects"]) for r in records),
        }
        for key in sorted(counts):
            group, _, name = key.partition(":")
            if name:
                stats.setdefault(group, {})[name] = counts[key]
            else:
                stats[key] = counts[key]
        write_json(outs["out"], records)
        write_json(outs["stats"], stats, indent=1)
    return stats
