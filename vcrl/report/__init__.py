"""The run report (`write_report`): figures with matplotlib and a self-contained report.html."""

from vcrl.report.page import write_report

__all__ = ["write_report"]
