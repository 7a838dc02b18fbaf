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
      - mlflow.experiment
      - mlflow.enabled
      - tracking
    outs:
      - data/tracking
    metrics:
      - metrics/tracking.json:
          cache: false

  base:
    cmd: python stages/base.py --params params.yaml
    deps:
      - stages/base.py
      - src/tracklmm/model
      - src/tracklmm/training
      - src/tracklmm/runs
      - src/tracklmm/tracking/keyobjects.py
      - src/tracklmm/ask.py
      - src/tracklmm/serving
      - data/prepared
      - data/drivelm
      - data/annotation/pretrain_qa.json
      - data/tracking
    params:
      - seed
      - mlflow.experiment
      - mlflow.enabled
      - training.model_preset
      - training.model_overrides
      - training.max_examples
      - training.metrics_dir
      - training.ray
      - training.base
    outs:
      - models/base
    metrics:
      - metrics/training/base.json:
          cache: false
    plots:
      - metrics/training/base_loss.csv:
          x: step
          y: loss
          cache: false

  pretraining:
    cmd: python stages/pretraining.py --params params.yaml
    deps:
      - stages/pretraining.py
      - src/tracklmm/model
      - src/tracklmm/training
      - src/tracklmm/runs
      - src/tracklmm/tracking/keyobjects.py
      - src/tracklmm/ask.py
      - src/tracklmm/serving
      - models/base
      - data/annotation/pretrain_qa.json
      - data/tracking
    params:
      - seed
      - mlflow.experiment
      - mlflow.enabled
      - training.model_preset
      - training.model_overrides
      - training.track_overrides
      - training.max_examples
      - training.metrics_dir
      - training.ray
      - training.pretraining
    outs:
      - models/pretrained
    metrics:
      - metrics/training/pretraining.json:
          cache: false
    plots:
      - metrics/training/pretraining_loss.csv:
          x: step
          y: loss
          cache: false

  finetuning:
    matrix:
      variant: ${training.finetuning.variants}
    cmd: python stages/finetuning.py --params params.yaml --variant ${item.variant}
    deps:
      - stages/finetuning.py
      - src/tracklmm/model
      - src/tracklmm/training
      - src/tracklmm/runs
      - src/tracklmm/tracking/keyobjects.py
      - src/tracklmm/ask.py
      - src/tracklmm/serving
      - models/base
      - models/pretrained
      - data/drivelm
      - data/tracking
    params:
      - seed
      - mlflow
      - training.model_preset
      - training.model_overrides
      - training.track_overrides
      - training.max_examples
      - training.metrics_dir
      - training.ray
      - training.finetuning.out_dir
      - training.finetuning.phase
      - training.finetuning.epochs
      - training.finetuning.warmup_epochs
      - training.finetuning.base_lr
      - training.finetuning.weight_decay
      - training.finetuning.batch_size
      - training.finetuning.grad_accum
      - training.finetuning.max_length
      - training.finetuning.mix_p
      - training.finetuning.checkpoint_every
      - training.finetuning.seed
    outs:
      - models/finetuned/${item.variant}
    metrics:
      - metrics/training/finetuning-${item.variant}.json:
          cache: false
    plots:
      - metrics/training/finetuning-${item.variant}_loss.csv:
          x: step
          y: loss
          cache: false

  evaluation:
    matrix:
      variant: ${training.finetuning.variants}
    cmd: python stages/evaluation.py --params params.yaml --variant ${item.variant}
    deps:
      - stages/evaluation.py
      - src/tracklmm/evaluation
      - src/tracklmm/model
      - src/tracklmm/training/collate.py
      - src/tracklmm/training/examples.py
      - src/tracklmm/tracking/keyobjects.py
      - src/tracklmm/runs
      - models/finetuned/${item.variant}
      - data/drivelm
      - data/tracking
    params:
      - seed
      - mlflow
      - evaluation
      - training.feature_cache
      - training.windows
      - training.finetuning.max_length
    outs:
      - data/evaluation/${item.variant}
    metrics:
      - metrics/evaluation/${item.variant}.json:
          cache: false

  report:
    cmd: python stages/report.py --params params.yaml
    deps:
      - stages/report.py
      - src/tracklmm/report
      - src/tracklmm/evaluation/breakdown.py
      - metrics/evaluation
      - data/evaluation
      - data/drivelm
    params:
      - report
      - evaluation.out_dir
      - evaluation.questions_dir
      - evaluation.split
    outs:
      - reports/results.md:
          cache: false
      - reports/results.png:
          cache: false
    metrics:
      - metrics/report.json:
          cache: false
