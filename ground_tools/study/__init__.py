"""The paper's study, split by job: grid, runner, results, stats, figures, report.

The command line is ``ground_tools.evaluation`` (``dfav-gcs eval``).
"""
