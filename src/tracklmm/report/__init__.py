"""The comparison table across variants: our version of the paper's Table 1."""
