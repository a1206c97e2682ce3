"""Closed-loop evaluation: trials over subjects and conditions with the paper's metrics."""
from .trials import (FAILURE_CLASSES, LOST_ABORT_STEPS, ScanResult, ScanTally, classify_failure, format_table,
                     run_scan, run_trials, save_results, summarize)

__all__ = ["FAILURE_CLASSES", "LOST_ABORT_STEPS", "ScanResult", "ScanTally", "classify_failure", "format_table",
           "run_scan", "run_trials", "save_results", "summarize"]
