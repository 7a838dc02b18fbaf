"""The DriveLM challenge metric (reference-exact, plus a labelled fixed mode) and its judges."""
