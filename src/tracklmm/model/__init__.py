"""The tracking-augmented LMM: trajectory encoders, fusion query former, LLaMA-Adapter-V2, CLIP."""
