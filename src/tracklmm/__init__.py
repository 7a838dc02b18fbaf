"""tracklmm: tracking-augmented multimodal LLMs for driving-scenario question answering."""

__version__ = "0.1.0"
