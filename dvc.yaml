stages:
  prepare:
    cmd: python stages/prepare.py --params params.yaml
    deps:
      - stages/prepare.py
      - src/tracklmm/data/synthetic
      - src/tracklmm/data/prepare.py
      - src/tracklmm/data/drivelm.py
      - src/tracklmm/data/nuscenes_db.py
      - src/tracklmm/data/geometry.py
      - src/tracklmm/data/ctag.py
    params:
      - seed
      - prepare
    outs:
      - data/prepared

  annotation:
    cmd: python stages/annotation.py --params params.yaml
    deps:
      - stages/annotation.py
      - src/tracklmm/annotation
      - src/tracklmm/tracking/windows.py
      - src/tracklmm/data/geometry.py
      - src/tracklmm/data/index.py
      - src/tracklmm/data/nuscenes_db.py
      - data/prepared
    params:
      - annotation
    outs:
      - data/annotation/pretrain_qa.json
    metrics:
      - metrics/annotation_stats.json:
          cache: false

  drivelm:
    cmd: python stages/drivelm.py --params params.yaml
    deps:
      - stages/drivelm.py
      - src/tracklmm/data/qa_sets.py
      - src/tracklmm/data/drivelm_format.py
      - src/tracklmm/data/drivelm.py
      - src/tracklmm/data/index.py
      - data/prepared
    params:
      - seed
      - drivelm
    outs:
      - data/drivelm
    metrics:
      - metrics/drivelm_stats.json:
          cache: false

  tracking:
    cmd: python stages/tracking.py --params params.yaml
    deps:
      - stages/tracking.py
      - src/tracklmm/tracking
      - src/tracklmm/runs/mlflow_runs.py
      - data/prepared
      - data/drivelm
      - data/annotation/pretrain_qa.json
    params:
      - seed
      - mlflow
      - tracking
    outs:
      - data/tracking
    metrics:
      - metrics/tracking.json:
          cache: false
