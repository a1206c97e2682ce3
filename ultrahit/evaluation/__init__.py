"""Closed-loop evaluation: trials over subjects and conditions with the paper's metrics."""
from .trials import format_table, run_trials, save_results, summarize

__all__ = ["format_table", "run_trials", "save_results", "summarize"]
