"""Evaluation on the simulated cell: measured figures, never hard-coded ones."""
