"""The report: results.json (plus navigation and embedding checks) -> report.md and report.html."""

from .build import build_sections, write_report
from .inputs import ReportInputs, load_inputs

__all__ = ["ReportInputs", "build_sections", "load_inputs", "write_report"]
