# Every knob of the pipeline, grouped by stage. Validated by src/tracklmm/config.py: unknown
# keys, wrong types and impossible values stop the stage with a message naming the key.
# This file is the embedded default (synthetic world, tiny models); params/real-nuscenes.yaml
# is the real-data preset.
seed: 0

prepare:
  source: synthetic          # synthetic | nuscenes
  out_dir: data/prepared     # index.json (+ the synthetic world) goes here
  synthetic:
    version: v1.0-synthetic
    scenes: {train: 10, val: 3, test: 3}
    samples_per_scene: 20    # key frames at 2 Hz (10 s scenes)
    sweeps_per_sample: 1     # LIDAR_TOP sweeps between key frames
    objects_per_scene: {min: 8, max: 14}
    image_width: 1600        # nuScenes' camera resolution: c-tags and Match's 16 px mean the same
    image_height: 900
    jpeg_quality: 90
    write_images: true
    write_lidar: true
    annotation_range_m: 60.0 # objects are annotated while within this range of the ego
  nuscenes:                  # used when source: nuscenes (see params/real-nuscenes.yaml)
    version: v1.0-trainval
    dataroot: /data/nuscenes
    drivelm_train: /data/drivelm/v1_1_train_nus.json
    drivelm_test: null
    image_base: null         # DriveLM image_paths are relative to this dir (default: the file's dir)
    val_scenes: []
    check_images: true
