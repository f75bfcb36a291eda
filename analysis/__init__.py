"""Analysis: long-format result frames → tables, figures and the report; `analysis.registry` says what each study
reports. Never runs jobs and knows nothing of the store layout (the caller hands it frames)."""

from analysis.act3 import act3_probe_table
from analysis.registry import REPORTS, StageResults, write_study_reports
from analysis.render import md_text, missing_section, to_latex, to_markdown, write_table
from analysis.report import Section, budget_section, table_section, write_report
from analysis.stats import PairedInterval, paired_t_interval
from analysis.tables import pooled_rows, rung_contrast_table

__all__ = [
    "REPORTS",
    "PairedInterval",
    "Section",
    "StageResults",
    "act3_probe_table",
    "budget_section",
    "md_text",
    "missing_section",
    "paired_t_interval",
    "pooled_rows",
    "rung_contrast_table",
    "table_section",
    "to_latex",
    "to_markdown",
    "write_report",
    "write_study_reports",
    "write_table",
]
