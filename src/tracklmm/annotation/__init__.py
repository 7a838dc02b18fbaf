"""Pretraining QA generation from nuScenes (the paper's Algorithm 1)."""
