"""The paper route rehearsed: stand-ins in the exact real formats, and the whole route run on them."""
