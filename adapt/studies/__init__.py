"""Layer 4: studies over jobs (the sweep and its report, comparisons, before/after)."""
