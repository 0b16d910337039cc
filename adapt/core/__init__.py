"""Layer 1 with features/ and models/: the evaluation protocol, the device rule, weight files."""
