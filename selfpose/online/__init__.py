"""Online phase: per-frame pose tracking and the AR assembly-guidance overlay."""
