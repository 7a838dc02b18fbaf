"""What a model is fed, shared by training, evaluation and ``ask``: examples read from the QA files
and their collation into batches (tokens, cached CLIP tokens, track windows)."""
