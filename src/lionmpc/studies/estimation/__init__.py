"""The estimation study (issue 11): output feedback on the paper's cell.

Open-loop estimation (an estimator beside the plant under a fixed current) and
closed-loop Formulation V charges with the estimator in the loop, against full state
feedback; EKF and MHE, with and without bias removal, from initial estimates 30 SOC
points wrong in both directions. Modules: :mod:`.config` (settings and the targets),
:mod:`.estimators` (the estimators by name), :mod:`.runs`, :mod:`.summary`,
:mod:`.figures`, :mod:`.reproduce` (``lionmpc reproduce estimation``).
"""

from lionmpc.studies.estimation.config import TARGETS, EstimationStudy
from lionmpc.studies.estimation.reproduce import reproduce_estimation
from lionmpc.studies.estimation.runs import EstimationRun, run_charge, run_open_loop
from lionmpc.studies.estimation.summary import run_metrics

__all__ = ["TARGETS", "EstimationRun", "EstimationStudy", "reproduce_estimation",
           "run_charge", "run_metrics", "run_open_loop"]
