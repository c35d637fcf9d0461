"""One NMPC charge from a :class:`~lionmpc.charge.config.ChargeConfig`, into a run folder.

A run folder holds:

* ``charge.csv`` (per sample), ``charge-dense.csv`` (the plant's dense trajectory, right
  limits included), ``charge.json`` (outcome, stop reason, summary of the loop), and
  ``charge.parquet`` / ``charge-dense.parquet`` where pyarrow is installed;
* ``record/``: the run streamed step by step as it ran (nothing is lost if it is killed;
  :meth:`~lionmpc.control.ClosedLoopResult.load` reads it back, ``--from-run`` starts
  from its last plant state);
* ``config.toml``: the resolved configuration (every value the run used, derived ones
  included): ``lionmpc charge --config RUN/config.toml --out NEW`` repeats the run;
* ``summary.json``: times to 80/95/99 % SOC, charge passed, bound violations in the plant
  (dense trajectory), failed and fallback steps, NMPC step times, all computed from the
  data written beside it;
* ``report.html``: the self-contained report (interactive figures of current, voltage,
  SOC and plating margin with the plant between samples, predictions, step times, the
  summary and the configuration; opens offline);
* ``log.txt``: solver and integrator diagnostics.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from lionmpc.charge.config import ChargeConfig, apply_mismatch, dumps_config, load_voltage_profile

RUN_NAME = "charge"
RECORD = "record"
#: IPOPT iteration limit per step [decision]: a cold start of Chen2020 at 2C from SOC
#: 20 % took 113-181 iterations when it converged, and 500 when its 120 s prediction ran
#: the electrolyte into depletion (where the model is guarded, not smooth; at 1C: 8
#: iterations; give --c-min to keep the prediction in the domain); the deadline (dt)
#: still bounds the time
MAX_ITER = 500


@dataclass
class ChargeResult:
    """What :func:`run_charge` returns.

    Attributes:
        folder: the run folder.
        summary: the numbers of ``summary.json``.
        result: the :class:`~lionmpc.control.ClosedLoopResult`.
        health: the run's :class:`~lionmpc.studies._health.RunHealth`.
        resolved: the derived settings the run used (voltage window, current limit, ...).
    """

    folder: Path
    summary: dict[str, Any]
    result: Any
    health: Any
    resolved: dict[str, Any]


def _load_params(source: str, option: str) -> Any:
    from lionmpc.params import ParameterFileError, load_p2d

    try:
        return load_p2d(source)
    except ParameterFileError as err:
        raise ValueError(f"{option}: {err}") from None


PYBAMM_PLANT = "pybamm"


def _pybamm_set_name(cfg: ChargeConfig) -> str | None:
    """``"Chen2020"`` for ``--plant pybamm:Chen2020``, ``""`` for ``--plant pybamm``,
    None for a lionmpc plant."""
    if cfg.plant == PYBAMM_PLANT:
        return ""
    if cfg.plant.startswith(PYBAMM_PLANT + ":"):
        name = cfg.plant.split(":", 1)[1].strip()
        if not name:
            raise ValueError("--plant pybamm:NAME needs a PyBaMM parameter set's name")
        return name
    return None


def resolve_cells(cfg: ChargeConfig) -> tuple[Any, Any]:
    """``(plant_params, model_params)``: the controller's cell, and the plant's (the same,
    another set, with the mismatch applied). For a PyBaMM plant the plant's lionmpc set
    gives its SOC window and cut-offs: ``pybamm`` the controller's cell (its DFN built by
    :func:`lionmpc.params.pybamm.to_pybamm`), ``pybamm:NAME`` PyBaMM's named set itself
    (converted by :func:`lionmpc.params.pybamm.from_pybamm` for the window only)."""
    model = _load_params(cfg.params, "--params")
    pb_name = _pybamm_set_name(cfg)
    if pb_name:
        from lionmpc.params.pybamm import from_pybamm

        if cfg.plant_mismatch:
            raise ValueError("--plant-mismatch applies to lionmpc plants and to --plant "
                             "pybamm, not to a named PyBaMM set")
        try:
            plant = from_pybamm(pb_name)
        except (ValueError, KeyError) as err:
            raise ValueError(f"--plant {cfg.plant}: {err}") from None
        return plant, model
    same = pb_name == "" or cfg.plant == "same"
    plant = model if same else _load_params(cfg.plant, "--plant")
    if cfg.plant_mismatch:
        plant = apply_mismatch(plant, cfg.plant_mismatch)
    return plant, model


def _make_plant(cfg: ChargeConfig, plant_p: Any) -> tuple[Any, Any]:
    """``(plant, plant_cell)``: a lionmpc :class:`Simulator` of the plant cell, or
    PyBaMM's DFN (``plant_cell`` then None)."""
    from lionmpc.models.p2d import P2DCell, P2DDiscretization
    from lionmpc.models.p2d.simulate import DEFAULT_OPTIONS
    from lionmpc.models.simulator import Simulator

    pb_name = _pybamm_set_name(cfg)
    if pb_name is None:
        cell = P2DCell(plant_p, P2DDiscretization.uniform(cfg.n_points, solid="full",
                                                          n_r=cfg.plant_n_r), name="plant")
        return Simulator(cell.dae, cfg.dt, DEFAULT_OPTIONS, substeps=cfg.substeps), cell
    import pybamm

    from lionmpc.params.pybamm import to_pybamm
    from lionmpc.plants.pybamm import PyBaMMPlant

    values = pybamm.ParameterValues(pb_name) if pb_name else to_pybamm(plant_p)
    plant = PyBaMMPlant(values, cfg.dt, soc_window=(plant_p.theta_min, plant_p.theta_max),
                        substeps=cfg.substeps)
    return plant, None


def resolved_settings(cfg: ChargeConfig, plant: Any, model: Any) -> dict[str, Any]:
    """The derived values of a run: voltage window from the plant cell's cut-offs, the
    current limit 3C of the controller's cell, the start SOC."""
    out = {
        "v_min": cfg.v_min if cfg.v_min is not None else float(plant.v_min),
        "v_max": cfg.v_max if cfg.v_max is not None else float(plant.v_max),
        "i_max": cfg.i_max if cfg.i_max is not None else 3.0 * float(model.one_c_current),
        "soc_stop": cfg.stop_soc,
    }
    if not cfg.from_run:
        out["soc0"] = cfg.soc0 if cfg.soc0 is not None else 0.0
    if cfg.feedback != "state":
        out["soc_guess"] = cfg.soc_guess if cfg.soc_guess is not None else out.get("soc0")
    if not out["v_min"] < out["v_max"]:
        raise ValueError(f"the voltage window [{out['v_min']}, {out['v_max']}] V is empty "
                         "(--v-min / --v-max against the cell's cut-offs)")
    return out


def nmpc_config(cfg: ChargeConfig, res: dict[str, Any]) -> Any:
    """The :class:`~lionmpc.control.NMPCConfig` of a charge."""
    from lionmpc.control import NMPCConfig

    i_max = res["i_max"]
    bounds: dict[str, tuple[float, float]] = {"V": (res["v_min"], res["v_max"])}
    if cfg.eta_min is not None:
        bounds["eta_plating"] = (cfg.eta_min, math.inf)
    if cfg.theta_surf_max is not None:
        bounds["theta_surf_max"] = (-math.inf, cfg.theta_surf_max)
    if cfg.c_min is not None:
        bounds["c_min"] = (cfg.c_min, math.inf)
    if cfg.objective == "soc":
        # (SOC error in %)^2 ~ 1e4 at the start of a charge: the NLP objective O(1)
        target: dict[str, Any] = {"controlled": "SOC", "setpoint": cfg.soc_target,
                                  "cost_scale": 1e-4}
    elif cfg.objective == "voltage":
        sp = (cfg.voltage_target if cfg.voltage_target is not None
              else load_voltage_profile(cfg.voltage_profile))
        target = {"controlled": "V", "setpoint": sp, "cost_scale": 1e2}
    else:  # min-time: as much current as the constraints allow
        target = {"controlled": "I_app", "setpoint": i_max, "cost_scale": 1.0 / i_max**2}
    return NMPCConfig(p=cfg.p, m=cfg.m, dt=cfg.dt, Q=cfg.Q, R=cfg.R,
                      u_bounds=(0.0, i_max), u_scale=i_max, output_bounds=bounds,
                      transcription=cfg.transcription, solver=cfg.solver,
                      rti=cfg.rti, jit=cfg.jit,
                      soft_penalty=1e6, max_iter=MAX_ITER, **target)


def _start_state(cfg: ChargeConfig, plant: Any, plant_cell: Any, plant_p: Any,
                 res: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    if not cfg.from_run:
        if plant_cell is None:  # PyBaMM's DFN: a rested cell on the set's SOC window
            th_p, th_n = plant_p.stoichiometries(res["soc0"])
            return plant.rest_state(th_p, th_n)
        return plant_cell.initial_state(res["soc0"])
    from lionmpc.control import ClosedLoopResult

    folder = Path(cfg.from_run)
    if not (folder / RECORD).is_dir():
        raise ValueError(f"--from-run {folder}: not a 'lionmpc charge' run folder (no "
                         f"{RECORD}/ inside)")
    earlier = ClosedLoopResult.load(folder / RECORD)
    if earlier.n_steps == 0:
        raise ValueError(f"--from-run {folder}: the run has no completed step")
    x, z = np.asarray(earlier.x[-1], float), np.asarray(earlier.z[-1], float)
    if x.size != plant.model.nx or z.size != plant.model.nz:
        raise ValueError(f"--from-run {folder}: its plant has {x.size} differential "
                         f"states, this plant {plant.model.nx}: the same plant, cell and "
                         "discretization (--plant, --n-points, --plant-n-r) are needed")
    return x, z


def _estimator(cfg: ChargeConfig, plant: Any, plant_cell: Any, model_cell: Any,
               res: dict[str, Any]) -> Any:
    from lionmpc.estimation.state_map import P2DStateMap

    if cfg.feedback == "state":
        if plant_cell is None:  # PyBaMM's DFN: its profiles onto the controller's nodes
            from lionmpc.plants.state_map import PyBaMMStateMap

            return PyBaMMStateMap(plant, model_cell)
        return P2DStateMap(plant_cell, model_cell)
    from lionmpc.studies.estimation.estimators import make_estimator

    guess = res.get("soc_guess")
    if guess is None:  # a start from an earlier run: the plant's SOC there
        guess = res["soc_start"]
    # the estimation study's set-up (covariances along the SOC direction); a filter needs
    # R_v > 0: 1 mV floor (stated in the --noise-v help)
    return make_estimator(cfg.feedback, cfg.estimator_bias, model_cell, cfg.dt,
                          guess, v_noise=max(cfg.noise_v, 1e-3))


def summarize(run: Any, res: Any, resolved: dict[str, Any], cfg: ChargeConfig
              ) -> dict[str, Any]:
    """The run's summary, every number from the plant's dense data and the per-step
    table (``run``: a :class:`~lionmpc.studies.p2d.runs.ChargeRun`)."""
    m, loop = run.summary(), res.summary()
    V, eta = run.V, run.eta_plating
    out: dict[str, Any] = {
        "Outcome": res.outcome, "Stop reason": res.stop_reason,
        "Steps": int(res.n_steps),
        "Time to 80 % SOC [s]": m["t80_s"], "Time to 95 % SOC [s]": m["t95_s"],
        "Time to 99 % SOC [s]": m["t99_s"], "Final SOC [%]": m["final_SOC"],
        "Charge passed [A.h.m-2]": m["charge_Ah_m2"], "Duration [s]": m["duration_s"],
        "Max cell voltage [V]": float(V.max()),
        "Min lithium plating overpotential [V]": float(eta.min()),
        "Upper voltage bound [V]": resolved["v_max"],
        "Max voltage violation [V]": float(max(V.max() - resolved["v_max"], 0.0)),
        "Current limit [A.m-2]": resolved["i_max"],
        "Max current [A.m-2]": float(np.max(run.I_app)),
        **{k: loop[k] for k in ("Failed steps", "Fallback steps", "NMPC solve time median [s]",
                                "NMPC solve time p95 [s]", "NMPC solve time max [s]")},
    }
    if cfg.eta_min is not None:
        out["Plating margin [V]"] = cfg.eta_min
        out["Max plating violation [V]"] = float(max(cfg.eta_min - eta.min(), 0.0))
    return out


def _write_parquet(frame: Any, path: Path) -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    frame.to_parquet(path, index=False)
    return True


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "never" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def format_summary(summary: dict[str, Any], folder: Path) -> str:
    """The one-screen summary printed at the end of a run."""
    width = max(len(k) for k in summary)
    lines = [f"lionmpc charge -> {folder}"]
    lines += [f"  {k:<{width}}  {_fmt(v)}" for k, v in summary.items()]
    return "\n".join(lines)


def run_charge(cfg: ChargeConfig, out: str | Path, progress: bool | IO[str] = False,
               guard: Any = None) -> ChargeResult:
    """Run the charge of ``cfg`` into the folder ``out`` (created; it must not hold a
    run yet). Everything is checked before the run starts (``ValueError`` naming the
    option). The run itself never raises: a failure or an interrupt ends it with the
    completed steps written and the reason in ``charge.json`` / ``summary.json``."""
    from lionmpc.control import NMPC, run_closed_loop
    from lionmpc.control.recording import SIDECAR
    from lionmpc.models.p2d import P2DCell, P2DDiscretization
    from lionmpc.studies.p2d.runs import LoopMonitor, from_closed_loop

    folder = Path(out)
    if (folder / RECORD / SIDECAR).exists():
        raise ValueError(f"--out {folder} already holds a charge run; choose another folder")
    plant_p, model_p = resolve_cells(cfg)
    res_set = resolved_settings(cfg, plant_p, model_p)
    ncfg = nmpc_config(cfg, res_set)
    plant, plant_cell = _make_plant(cfg, plant_p)
    model_cell = P2DCell(model_p, P2DDiscretization.uniform(cfg.n_points, solid="full",
                                                            n_r=cfg.model_n_r), name="model")
    x0, z0 = _start_state(cfg, plant, plant_cell, plant_p, res_set)
    soc_start = float(plant.model.evaluate_outputs(x0, z0, np.zeros(1))["SOC"])
    res_set["soc_start"] = min(max(soc_start, 0.0), 100.0)
    estimator = _estimator(cfg, plant, plant_cell, model_cell, res_set)
    ctrl = NMPC(model_cell.dae, ncfg)
    steps = max(1, round(cfg.t_max / cfg.dt))
    folder.mkdir(parents=True, exist_ok=True)
    resolved_options = {k: v for k, v in res_set.items() if k != "soc_start"}
    (folder / "config.toml").write_text(dumps_config(cfg, resolved_options), encoding="utf-8")
    monitor = LoopMonitor(steps, res_set["soc_stop"], guard, progress, "charge")
    noise = {"V": cfg.noise_v} if cfg.feedback != "state" and cfg.noise_v > 0 else None
    try:
        res = run_closed_loop(ctrl, plant, x0, z0, steps, u0=0.0, stop=monitor,
                              estimator=estimator, measurement_noise=noise, seed=cfg.seed,
                              record=folder / RECORD)
    finally:
        monitor.close()
    monitor.settle(res, folder / RECORD)
    # a plant that left the model's domain makes the run failed (data kept)
    run = from_closed_loop(RUN_NAME, res, monitor.health(RUN_NAME, res, cfg.dt))
    health = run.health
    res.to_csv(folder / f"{RUN_NAME}.csv")
    _write_parquet(res.to_frame(), folder / f"{RUN_NAME}.parquet")
    _write_parquet(res.to_dense_frame(), folder / f"{RUN_NAME}-dense.parquet")
    summary = summarize(run, res, res_set, cfg)
    summary["Health"] = health.outcome
    problem = health.problem()
    summary["Problem"] = problem
    (folder / "summary.json").write_text(json.dumps(_json_ready(summary), indent=2) + "\n",
                                         encoding="utf-8")
    if res.n_steps:
        _write_report(res, folder, cfg, res_set)
    return ChargeResult(folder=folder, summary=summary, result=res, health=health,
                        resolved=res_set)


def _write_report(res: Any, folder: Path, cfg: ChargeConfig, res_set: dict[str, Any]
                  ) -> None:
    """``report.html`` of the run, with the resolved configuration as its table."""
    from lionmpc.charge.config import OPTIONS
    from lionmpc.report import write_run_report

    config = {o.key: getattr(cfg, o.key) for o in OPTIONS}
    config.update(res_set)
    write_run_report(res, folder / "report.html", name=RUN_NAME, config=config)


def _json_ready(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in d.items()}


def print_summary(result: ChargeResult, stream: IO[str] = sys.stdout) -> None:
    """Print the one-screen summary."""
    print(format_summary(result.summary, result.folder), file=stream, flush=True)
