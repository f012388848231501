"""Scoring a run: ground truth, metrics, FIM baselines, raw-data peers, sensor combinations, report."""
