"""Analysis: pure functions from long-format results frames to tables, Markdown/LaTeX and reports.

Reads data frames only; never runs jobs and knows nothing of the store layout.
"""

from analysis.act3 import act3_probe_table
from analysis.render import missing_section, to_latex, to_markdown, write_table
from analysis.report import Section, table_section, write_report
from analysis.stats import PairedInterval, paired_t_interval
from analysis.tables import pooled_rows, rung_contrast_table

__all__ = [
    "PairedInterval",
    "Section",
    "act3_probe_table",
    "missing_section",
    "paired_t_interval",
    "pooled_rows",
    "rung_contrast_table",
    "table_section",
    "to_latex",
    "to_markdown",
    "write_report",
    "write_table",
]
