"""The workspace's report page, see :mod:`etmvs_cli.report.page`."""

from etmvs_cli.report.page import REPORT_NAME, report_html, write_report

__all__ = ["REPORT_NAME", "report_html", "write_report"]
