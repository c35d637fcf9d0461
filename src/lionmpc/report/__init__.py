"""Self-contained HTML reports (``report.html``) of runs, studies and ``reproduce all``.

* :func:`write_run_report`: one closed loop, from a :class:`ClosedLoopResult` or from
  its files (a run record folder, or the ``<run>.csv`` of ``to_csv``);
* :func:`write_study_report`: every run of a study's output folder side by side (e.g.
  NMPC against CC-CV);
* :func:`write_index_report`: the output folder of ``lionmpc reproduce all``: every
  paper figure and table beside the paper's reported values, our discrepancies stated
  from the data.

Figures are interactive plotly figures with plotly's JavaScript embedded, so the file
opens offline; every number is computed from the run's tables (:mod:`.metrics`).
"""

from lionmpc.report.data import RunData, find_runs
from lionmpc.report.index import write_index_report
from lionmpc.report.metrics import run_summary
from lionmpc.report.run import write_run_report
from lionmpc.report.study import write_study_report

__all__ = ["RunData", "find_runs", "run_summary", "write_index_report", "write_run_report",
           "write_study_report"]
