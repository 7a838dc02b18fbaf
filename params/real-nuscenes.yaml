# Real-data preset: nuScenes + DriveLM-nuScenes on disk. Fill in the paths, then
#   dvc repro --params ... (or copy this file over params.yaml / use `dvc exp run -S`).
# Model sizes for the paper's configuration are added here as their stages land.
seed: 0

prepare:
  source: nuscenes
  out_dir: data/prepared
  synthetic:                 # unused with source: nuscenes; kept so one schema fits both
    version: v1.0-synthetic
    scenes: {train: 10, val: 3, test: 3}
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
