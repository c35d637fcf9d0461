"""Operating a :class:`~lionmpc.models.p2d.model.P2DCell`: CC, CV, CC-CV and current profiles.

Each protocol is a sequence of constant-input segments integrated by IDAS
(:mod:`~lionmpc.models.p2d.simulate.engine`), with the cut-off and domain events of
:mod:`~lionmpc.models.p2d.simulate.events` checked at least every 10 s of simulated
time and located inside their step, also after an integrator failure; the result is a
:class:`~lionmpc.models.p2d.simulate.solution.P2DSolution`. At every input jump the
algebraic states are re-initialized (Newton on ``g(x, z, u) = 0``).

Leaving the model's domain (electrolyte concentration or particle surface stoichiometry
at their limits, a voltage outside [0, 6] V, or a persistent integrator failure) is not
an exception: the solution up to that point is returned with a ``"domain: ..."`` reason.

Experiments as PyBaMM users write them ("Charge at 3C until 4.2 V", ...) are parsed by
:mod:`~lionmpc.models.p2d.simulate.experiment` and run by
:func:`~lionmpc.models.p2d.simulate.experiment_runner.simulate_experiment`; a current
profile from a CSV file is read by :func:`~lionmpc.models.p2d.simulate.profile_csv.read_profile`.

Sign convention: ``I_app > 0`` [A/m^2] **charges** the cell.
"""

from lionmpc.models.p2d.simulate.engine import DT_CHECK
from lionmpc.models.p2d.simulate.events import (
    REASON_C_ZERO,
    REASON_END,
    REASON_FAILED,
    REASON_I_CUT,
    REASON_T_MAX,
    REASON_THETA_0,
    REASON_THETA_1,
    REASON_V_DOMAIN,
    REASON_V_MAX,
    REASON_V_MIN,
    REASON_WORK,
)
from lionmpc.models.p2d.simulate.experiment import (
    ExperimentStep,
    ExperimentSyntaxError,
    Termination,
    parse_experiment,
    parse_step,
)
from lionmpc.models.p2d.simulate.experiment_runner import (
    ExperimentSolution,
    simulate_experiment,
)
from lionmpc.models.p2d.simulate.profile_csv import read_profile
from lionmpc.models.p2d.simulate.protocols import (
    C_RATE_LIMIT,
    DEFAULT_OPTIONS,
    DT_OUT_MIN,
    MAX_POINTS,
    T_MAX_LIMIT,
    simulate_cc,
    simulate_cccv,
    simulate_cv,
    simulate_profile,
)
from lionmpc.models.p2d.simulate.solution import P2DSolution

__all__ = [
    "C_RATE_LIMIT",
    "DEFAULT_OPTIONS",
    "DT_CHECK",
    "DT_OUT_MIN",
    "MAX_POINTS",
    "REASON_C_ZERO",
    "REASON_END",
    "REASON_FAILED",
    "REASON_I_CUT",
    "REASON_THETA_0",
    "REASON_THETA_1",
    "REASON_T_MAX",
    "REASON_V_DOMAIN",
    "REASON_V_MAX",
    "REASON_V_MIN",
    "REASON_WORK",
    "T_MAX_LIMIT",
    "ExperimentSolution",
    "ExperimentStep",
    "ExperimentSyntaxError",
    "P2DSolution",
    "Termination",
    "parse_experiment",
    "parse_step",
    "read_profile",
    "simulate_cc",
    "simulate_cccv",
    "simulate_cv",
    "simulate_experiment",
    "simulate_profile",
]
