"""P2D NMPC studies: paper Formulations IV-VI (Figs. 4-6), CC-CV, a plating stress test,
output feedback, and NMPC against CC-CV at equal safety.

Every run is closed loop against a plant that is not the controller's model: by
default the paper's mismatched pair (Table AIV): the controller's model has ``Ds_p =
2.4e-14`` and ``k_p = 7.567e-10``, the plant has Table AIII. Any other parameter sets
can be given for both (``P2DStudy(plant_params=..., model_params=...)``); windows and
current limits then follow the plant's set (:mod:`.cells`). Full state feedback from a
rested cell at SOC 0 % (except the EKF run).

Modules: :mod:`.cells` (the parameter sets and the limits they give), :mod:`.config`
(settings), :mod:`.runs` (one charge, its dense data and how it ended),
:mod:`.comparison` (CC-CV against NMPC), :mod:`.report` (tables, figures),
:mod:`.reproduce` (the whole study, written as it goes).
"""

from lionmpc.studies.p2d.cells import C_RATES, PAPER_CURRENTS, CellSet
from lionmpc.studies.p2d.comparison import (
    CCCVSearch,
    TaperOnset,
    fastest_plating_free_cccv,
    taper_onset,
)
from lionmpc.studies.p2d.config import (
    PAPER_TIMES_S,
    VI_DURATION_S,
    P2DStudy,
    ScaledSetpoint,
    voltage_setpoint,
)
from lionmpc.studies.p2d.reproduce import (
    INTERRUPTED_MARK,
    check_records,
    reproduce_cccv_comparison,
    reproduce_p2d,
)
from lionmpc.studies.p2d.runs import ChargeRun, run_cccv, run_nmpc, run_nmpc_output_feedback

__all__ = [
    "C_RATES",
    "INTERRUPTED_MARK",
    "PAPER_CURRENTS",
    "PAPER_TIMES_S",
    "VI_DURATION_S",
    "CCCVSearch",
    "CellSet",
    "ChargeRun",
    "P2DStudy",
    "ScaledSetpoint",
    "TaperOnset",
    "check_records",
    "fastest_plating_free_cccv",
    "reproduce_cccv_comparison",
    "reproduce_p2d",
    "run_cccv",
    "run_nmpc",
    "run_nmpc_output_feedback",
    "taper_onset",
    "voltage_setpoint",
]
