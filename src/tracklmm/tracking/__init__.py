"""Detections in, 3-D multi-object tracks out, and track windows in the model's convention."""
