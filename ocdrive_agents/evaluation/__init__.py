"""Closed-loop evaluation: the protocol (incidents, take-over, metrics), rollout records and the
rollout command, the expert quality benchmark, and the report (figures and tables)."""
