"""Devkit-free closed- and open-loop runs with nuPlan's metrics and aggregation."""
