"""Evaluation above `vo/` and `metrics`: experiments, tables, statistics, figures and the HTML report."""
