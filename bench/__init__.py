"""The harness: detection, metrics, experiments, reports and the command line."""
