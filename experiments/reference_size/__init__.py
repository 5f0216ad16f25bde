"""Is the reference set's size what limits the baseline-relative score within a shift? (issue 24)."""
