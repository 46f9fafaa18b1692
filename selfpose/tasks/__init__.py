"""Tasks of the selfpose pipeline."""
