"""Flows of the selfpose pipeline."""
