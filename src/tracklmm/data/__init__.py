"""Data access: nuScenes (through the devkit), the synthetic world, DriveLM files."""
