"""Flight analysis: metrics (pure functions) and the summary of a run log."""
