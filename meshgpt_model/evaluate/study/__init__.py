"""The paper's user study (Table 2): pairs of meshes from two methods, a vote per question per
pair, and the preference share with a 95 % Wilson interval.

:mod:`.store` creates a study (one SQLite file plus its folder of shown meshes) and reports on it;
:mod:`.server` is the web app participants use. Imports :mod:`meshgpt_data` (readers, the
renderer, the browse viewer's static files); nothing in the project imports this package except
the CLI.
"""

from .store import QUESTIONS, StudyError, create_study, report_table, study_report, wilson_interval

__all__ = ["QUESTIONS", "StudyError", "create_study", "report_table", "study_report", "wilson_interval"]
