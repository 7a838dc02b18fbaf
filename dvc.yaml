stages:
  prepare:
    cmd: python stages/prepare.py --params params.yaml
    deps:
      - stages/prepare.py
      - src/tracklmm/data
      - src/tracklmm/config.py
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
