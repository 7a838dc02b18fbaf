# Real-data preset: nuScenes + DriveLM-nuScenes on disk. Fill in the paths, then
#   dvc repro --params ... (or copy this file over params.yaml / use `dvc exp run -S`).
# Model sizes for the paper's configuration are added here as their stages land.
seed: 0

mlflow:                      # tracking URI: src/tracklmm/env.py (absolute sqlite under mlruns/)
  experiment: tracklmm
  enabled: true
  ablation: default          # tag on every training run; set per experiment: dvc exp run -S mlflow.ablation=...

prepare:
  source: nuscenes
  out_dir: data/prepared
  synthetic:                 # unused with source: nuscenes; kept so one schema fits both
    version: v1.0-synthetic
    scenes: {train: 10, val: 3, test: 3, base: 8}   # base: scenes only the tiny base LMM sees
    samples_per_scene: 20
    sweeps_per_sample: 1
    objects_per_scene: {min: 8, max: 14}
    image_width: 1600
    image_height: 900
    jpeg_quality: 90
    write_images: true
    write_lidar: true
    annotation_range_m: 60.0
  nuscenes:
    version: v1.0-trainval                       # or v1.0-mini
    dataroot: /data/nuscenes                     # holds v1.0-trainval/, samples/, sweeps/, maps/
    drivelm_train: /data/drivelm/v1_1_train_nus.json
    drivelm_test: /data/drivelm/v1_1_val_nus_q_only.json   # questions only; answers are held by the server
    image_base: null         # DriveLM's "../nuscenes/samples/..." paths resolve against the file's dir
    val_scenes: []           # DriveLM train scenes to hold out for validation (names or tokens)
    check_images: true
    ctags_outside_image: error   # or drop_qa: leave the QA (key-object entry) holding it out of training, counted; question files keep every QA

annotation:                  # pretraining QAs (paper Algorithm 1); rules: src/tracklmm/annotation/kinematics.py
  out: data/annotation/pretrain_qa.json
  stats: metrics/annotation_stats.json
  splits: [train]
  window: 5                  # current key frame + 4 previous (2 s at 2 Hz)
  min_track_frames: 3        # fewer observed frames: no kinematics questions for that track
  max_objects: 6             # key objects per sample, nearest to the ego first
  max_range_m: 40.0
  min_visibility: 2          # nuScenes visibility token (2 = at least 40 % visible)
  accel_threshold: 0.3       # m/s^2: beyond +/- this, accelerating / decelerating
  moving_speed: 0.3          # m/s: below this an object is not moving
  straight_deg: 30.0         # mean velocity within this of the ego's axis: going straight
  prediction: constant_acceleration   # or constant_velocity
  horizon_s: 0.5             # "after the last observed point": one key-frame step ahead
  colour: {enabled: true, decode_scale: 4, shrink: 0.8, min_pixels: 12}
  workers: 2                 # processes; scenes are independent

drivelm:                     # fine-tuning set (train) and test-format sets (val, test) from DriveLM files
  out_dir: data/drivelm
  stats: metrics/drivelm_stats.json
  mode: fixed                # or reference: the challenge scripts' behaviour, defects included
  train_set: all            # fine-tuning QAs: all (every train QA) or test_format
  train_mcq_copies: 0        # the challenge training set as it is (a 7B LLaMA reads MCQs untrained)
  train_direct_copies: 0     # copies of each train moving-status / behaviour QA as DriveLM asks it (answer text; for mcq_answer: likelihood)

tracking:                    # detections -> tracks -> AMOTA -> per-question key-object windows
  out_dir: data/tracking
  metrics: metrics/tracking.json
  detections: /data/detections/centerpoint_val.json        # or the path of any detector's nuScenes detection-results JSON
  external_tracks: null      # a tracker's nuScenes tracking-results JSON (e.g. 3DMOTFormer): used instead of ours
  eval_split: val
  devkit_eval_split: null  # AMOTA on the official split of the version: val on v1.0-trainval, mini_val on v1.0-mini
  gt_only_splits: [train, val]   # published detections cover nuScenes val / test only; with your own train detections empty this (the paper mixes tracker tracks into training)
  simulated_detector:        # error model, see src/tracklmm/tracking/detections.py
    detect_prob: [0.55, 0.8, 0.92, 0.97]   # by nuScenes visibility token 1..4
    no_points_factor: 0.2
    position_sigma: 0.08     # m, plus position_sigma_per_m x range
    position_sigma_per_m: 0.004
    size_sigma: 0.05         # relative (log-normal)
    yaw_sigma: 0.08          # rad
    velocity_sigma: 0.15     # m/s, plus velocity_sigma_per_m x range
    velocity_sigma_per_m: 0.01
    class_confusion: 0.03    # car <-> truck
    false_positives_per_sample: 1.5
    score_noise: 0.05
  tracker:
    matching: greedy         # or hungarian
    motion: centerpoint      # or kalman (constant velocity)
    max_age: 3
    gates: {car: 4.0, truck: 4.0, bus: 5.5, trailer: 3.0, pedestrian: 1.0, motorcycle: 13.0, bicycle: 3.0}
  key_objects:
    window: 5
    max_objects: 6
    min_score: 0.3           # the paper's confidence filter, applied after tracking
    nms_iou: 0.1             # class-agnostic bird's-eye-view NMS
    max_range_m: 60.0
    ctag_max_px: 64.0        # a c-tag names the object projecting nearest to it only this close (px; README, Tracking)

training:                    # base -> pretraining -> finetuning, each inside Ray Train (src/tracklmm/training/)
  model_preset: paper            # src/tracklmm/model/presets/<name>.json
  variants: [image, video, tracks, tracks_nopretrain]
  model_overrides: {}        # 'part.field': value on the preset, every model, e.g. {trajectory.depth: 4}
  track_overrides: {}        # the same for the tracks model only, e.g. {query_former.fusion: tokens, share_encoders: true}
  feature_cache: .cache/clip_features   # frozen CLIP tokens per image, shared by every stage
  runs_dir: runs/ray         # Ray Train storage (absolute at run time, inside the repo)
  metrics_dir: metrics/training   # <run>.json (dvc metrics) and <run>_loss.csv (dvc plots)
  max_examples: null         # use only the first N examples of each stage (smoke runs)
  ray:
    num_workers: 2
    use_gpu: true
    cpus_per_worker: 1
    max_failures: 2          # worker restarts from the last checkpoint before the run fails
    address: null            # null: local Ray; "auto" inside `ray job submit`
  base:
    source: convert
    out_dir: models/base
    inputs: image              # unused with source: convert
    vocab_size: 2048
    split_digits: false       # true: numbers tokenised digit by digit, as Llama's tokenizer does (issue 20's recipe)
    llm_path: /data/llama-2-7b-hf
    adapter_checkpoint: /data/llama_adapter/BIAS-7B.pth
    tokenizer_path: null       # null: the tokenizer files in llm_path
    clip_checkpoint: /data/clip/ViT-L-14-openai.safetensors   # open_clip weights of OpenAI's ViT-L/14 (BIAS-7B ships no CLIP)
    phase: base
    epochs: 1
    warmup_epochs: 1
    base_lr: 0.001
    weight_decay: 0.02
    batch_size: 4
    grad_accum: 1
    max_length: 256
    mix_p: 0.0
    checkpoint_every: 200
    grad_clip: null           # global gradient-norm clipping; null: none, as the released code
  pretraining:               # trajectory encoders on the annotation QAs, base frozen
    out_dir: models/pretrained
    phase: pretraining
    epochs: 150
    warmup_epochs: 5
    base_lr: 0.0001
    weight_decay: 0.05
    batch_size: 4
    grad_accum: 1
    max_length: 256
    mix_p: 0.25
    checkpoint_every: 200
    grad_clip: null           # global gradient-norm clipping; null: none, as the released code
  finetuning:                # DriveLM fine-tuning, one run per variant (a DVC matrix)
    out_dir: models/finetuned
    seed: null                 # null: the top-level seed; a seeds sweep sets it (dvc exp run -S training.finetuning.seed=1)
    annotation_share: 0.0      # fraction of the train scenes' pretraining QAs rehearsed in every variant's fine-tuning (ours)
    phase: finetuning
    epochs: 4
    warmup_epochs: 1
    base_lr: 0.001
    weight_decay: 0.02
    batch_size: 4
    grad_accum: 1
    max_length: 256
    mix_p: 0.25              # the paper's best GT / tracker mix
    checkpoint_every: 200
    grad_clip: null           # global gradient-norm clipping; null: none, as the released code

evaluation:                  # generate answers for the test-format questions, score with the DriveLM metric
  split: test                # the challenge test file (questions only): predictions + submission.json, no scores; for scores set val_scenes and split val
  out_dir: data/evaluation   # <variant>/predictions.json, submission.json
  metrics_dir: metrics/evaluation
  judge: openai
  judge_url: https://api.openai.com/v1   # any OpenAI-compatible endpoint
  judge_model: gpt-3.5-turbo
  judge_key_env: OPENAI_API_KEY          # the key is read from this environment variable only
  judge_temperature: 0.0     # the reference used 0.6; 0 for reproducible scores
  judge_cache: .cache/judge.sqlite
  judge_failures: fail         # or missing: the judge term marked missing (no Match, no final, not comparable)
  mode: reference
  preset: nuscenes
  batch_size: 8
  max_new_tokens: 128
  track_source: tracker      # the paper evaluates with tracker tracks
  mcq_answer: generate         # or likelihood: each option's text scored as the answer, the best one's letter (ours; README, Results)
  submission:                # the challenge's wrapper of predictions.json -> <out_dir>/<variant>/submission.json
    method: tracklmm
    team: ""
    authors: []
    email: ""
    institution: ""
    country: ""

report:                      # one table across variants (the paper's Table 1 on our data)
  markdown: reports/results.md
  plot: reports/results.png
  summary: metrics/report.json
