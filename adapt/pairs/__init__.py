"""Layer 2: pair sources as matcher inputs (rendered pairs, homographies, MegaDepth, posed
photos)."""
