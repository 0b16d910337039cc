"""Layer 3: the jobs (recipe schema, fine-tuning, pretraining, evaluation, confidence, export)."""
