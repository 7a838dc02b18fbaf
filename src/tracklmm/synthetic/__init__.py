"""The embedded default world: a simulator whose ground truth is known, written as nuScenes."""
