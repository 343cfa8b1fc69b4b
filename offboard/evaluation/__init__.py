"""Trajectory and map metrics, and the evaluation report (JSON + Markdown + plot)."""
