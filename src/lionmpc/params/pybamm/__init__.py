"""PyBaMM interoperability: ``pybamm.ParameterValues`` <-> lionmpc P2D parameter sets.

Needs the optional extra ``lionmpc[pybamm]``; PyBaMM is imported only when a function
of this module is called.

:func:`from_pybamm` converts a named PyBaMM set (``"Chen2020"``, ``"Marquis2019"``, or
any ``pybamm.ParameterValues``) into :class:`~lionmpc.models.p2d.P2DParameters`;
:func:`to_pybamm` is the reverse, so the same cell runs in PyBaMM's DFN. The mapping,
term by term (PyBaMM's DFN with ``thermal="isothermal"``, no SEI, no plating, no
contact resistance, current collectors of the 1-D model):

=========================================  ==============================================
lionmpc                                    PyBaMM
=========================================  ==============================================
``l_*``, ``eps_*``, ``brugg_*``            thicknesses, porosities, "Bruggeman
                                           coefficient (electrolyte)"
``epsf = 1 - eps - active``                "... active material volume fraction"
``sigma (1 - eps - epsf)^b``               ``sigma_pb (1 - eps)^b`` (PyBaMM's solid
                                           fraction ``1 - eps`` includes the filler):
                                           ``sigma = sigma_pb ((1 - eps) / (1 - eps -
                                           epsf))^b``, ``b`` = "Bruggeman coefficient
                                           (electrode)"
``k``                                      ``j0 = F k c_e^0.5 cs^0.5 (cs_max - cs)^0.5``
                                           (checked numerically to be of this form)
``Ds``, ``t_plus``, ``sigma``              numbers; PyBaMM functions of stoichiometry
                                           or T are evaluated at the set's T and must be
                                           constant over the window
``tdf = (1 - t+) TDF``                     PyBaMM's chi = 2 (1 - t+) TDF
``U(theta, T)``                            ``U_ref(sto) + (T - T_ref) dU/dT(sto)``
``D_e(c, T)``, ``kappa_e(c, T)``           the electrolyte functions
``F``, ``R``                               ``pybamm.constants`` (see
                                           :func:`pybamm_constants` for the reverse)
``T``                                      "Ambient temperature [K]"
``cs0 = theta_100 cs_max``                 PyBaMM's electrode-SOH window (x_100, y_100)
                                           at its "Open-circuit voltage at 0% / 100% SOC"
``ocv_min``                                "Open-circuit voltage at 0% SOC [V]"
``v_min``, ``v_max``                       the lower/upper voltage cut-offs
``electrode_area``                         electrode height x width
``n_electrode_pairs``                      "Number of electrodes connected in parallel"
=========================================  ==============================================

Not mapped (PyBaMM terms that the lionmpc P2D model does not have): the OCP barrier
``U_asymptotes`` that PyBaMM adds to every OCP (below 1e-9 V for stoichiometries in
[0.005, 0.995], about 1 mV at 1e-3), the square-root regularisation of j0 near
cs = 0 / cs_max, the double layer, SEI, plating, thermal models and the clipping of
stoichiometries to [1e-10, 1 - 1e-10]. A contact resistance other than 0, more than one
cell in series or a charge-transfer coefficient other than 0.5 raise ``ValueError``.

Functions are converted *exactly* where PyBaMM's expression tree (built by calling the
parameter function on ``pybamm.InputParameter`` symbols) uses only nodes our grammar
(:mod:`lionmpc.params.expressions`) has: numbers, ``+ - * / **``, negation, ``abs``,
``exp log sqrt sin cos sinh cosh tanh asinh atan``. Otherwise (``pybamm.Interpolant``,
``maximum``, ``erf``, ...) the function is tabulated into a
:class:`~lionmpc.params.tables.Table1D` (B-spline) on :data:`.convert.TABLE_POINTS` uniform
points of :data:`.convert.OCP_TABLE_SPAN` (OCPs) or :data:`.convert.ELECTROLYTE_TABLE_SPAN` x c0
(electrolyte functions, at the set's T), and the maximum deviation from PyBaMM at the
midpoints of the grid is reported in :attr:`PyBaMMConversion.notes`. A non-monotone
OCP is refused, or with ``repair_ocp=True`` tabulated with its rising stretch bridged
(Marquis2019's graphite OCP, 72 uV). Ecker2015 is refused: its positive particle
diffusivity depends on stoichiometry.

Modules: :mod:`.trees` (PyBaMM expression trees <-> our grammar), :mod:`.convert`
(PyBaMM -> lionmpc), :mod:`.export` (lionmpc -> PyBaMM). Measured accuracy of the
conversion and of the P2D model on the converted cells: ``docs/validation.md``.
"""

from lionmpc.params.pybamm.convert import (
    PyBaMMConversion,
    convert_pybamm,
    from_pybamm,
    soc_window_ocvs,
)
from lionmpc.params.pybamm.export import pybamm_constants, to_pybamm
from lionmpc.params.pybamm.trees import UnsupportedNode, function_to_pybamm, symbol_to_text

__all__ = [
    "PyBaMMConversion",
    "UnsupportedNode",
    "convert_pybamm",
    "from_pybamm",
    "function_to_pybamm",
    "pybamm_constants",
    "soc_window_ocvs",
    "symbol_to_text",
    "to_pybamm",
]
