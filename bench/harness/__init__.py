"""The truth-reading harness: metrics, the truth oracle, the paper experiments, sweeps, conditions, regress, reports."""
