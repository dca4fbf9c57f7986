"""``gcs bench``: speed figures as medians, with a baseline timed in the same process."""
