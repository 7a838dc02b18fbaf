"""Datasets, collate, the shared train loop, and its Ray Train launcher."""
