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
