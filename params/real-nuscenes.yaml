# The paper route: nuScenes + DriveLM-nuScenes, Llama-2-7B, LLaMA-Adapter V2 and CLIP ViT-L/14 on
# disk, GPUs. Only what differs from params.yaml (the embedded default); apply it with
#   python -m tracklmm.presets params/real-nuscenes.yaml
# (sets these values in params.yaml, keeping its comments; `git checkout params.yaml` undoes it),
# then set the /data paths to yours and, for a test-split submission, evaluation.submission.
# Each knob is explained where params.yaml sets it; the paper's values are PAPER.md's.

prepare:
  source: nuscenes
  nuscenes:
    drivelm_test: /data/drivelm/v1_1_val_nus_q_only.json   # questions only: the answers are the challenge server's

annotation:
  splits: [train]              # Algorithm 1 on the train scenes

drivelm:
  train_set: all               # every train QA, as the released fine-tuning does
  train_direct_copies: 0

tracking:
  detections: /data/detections/centerpoint_val.json   # any detector's nuScenes detection-results JSON
  gt_only_splits: [train, val] # published detections cover val / test only; with train detections of your own, empty it

training:
  model_preset: paper          # src/tracklmm/model/presets/paper.json: Llama-2-7B, CLIP ViT-L/14, the paper's encoders
  variants: [image, video, tracks, tracks_nopretrain]
  model_overrides: {}          # the tiny world's readout and fusion choices are not the paper's
  ray:
    num_workers: 2
    use_gpu: true
    cpus_per_worker: 1
  base:
    source: convert            # built from the user's weights, not trained
    inputs: image
    vocab_size: 2048
    split_digits: false
    llm_path: /data/llama-2-7b-hf
    adapter_checkpoint: /data/llama_adapter/BIAS-7B.pth
    clip_checkpoint: /data/clip/ViT-L-14-openai.safetensors   # OpenAI's ViT-L/14 as open_clip weights (BIAS-7B has none)
    phase: base
    epochs: 1
    warmup_epochs: 1
    base_lr: 0.001
    batch_size: 4
  pretraining:
    epochs: 150
    warmup_epochs: 5
    base_lr: 0.0001
    batch_size: 4
  finetuning:
    phase: finetuning
    epochs: 4
    warmup_epochs: 1
    base_lr: 0.001
    batch_size: 4

evaluation:
  judge: openai                # ChatGPT as the challenge asks (OPENAI_API_KEY; evaluation.judge_* in params.yaml)
  mode: reference              # the challenge scripts' behaviour, defects included
  batch_size: 8
  max_new_tokens: 128
  mcq_answer: generate         # the model writes the letter, as the challenge's models do
