"""A run's machinery, torch-free at import: config, the portable checkpoint and its replay,
metrics, atomic files, the evaluation protocols."""
