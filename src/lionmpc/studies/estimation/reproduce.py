"""``lionmpc reproduce estimation``: the whole study into a folder.

Writes, into ``out``: per run ``<run>.csv`` (per sample: plant and estimated SOC,
plating overpotential and voltage, estimator diagnostics) and ``<run>-dense.csv`` (the
plant between samples), ``<run>.json`` for the charges (outcome, loop summary),
figures (``estimation-open.png``, ``estimation-parameters.png`` when parameters are
estimated, ``charge-<I>A.png`` and ``charge-<I>A-estimates.png`` per charge current),
``estimation-summary.md`` (the summary table against the issue's targets) and
``estimation-summary.json`` (the same numbers).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lionmpc._validation import frame_to_csv
from lionmpc.runtime import InterruptGuard, RunInterrupted
from lionmpc.studies._report import markdown_table, write_text
from lionmpc.studies.estimation.config import EstimationStudy
from lionmpc.studies.estimation.estimators import available, bias_kinds
from lionmpc.studies.estimation.figures import plot_charges, plot_estimates, plot_parameters
from lionmpc.studies.estimation.runs import STATE, EstimationRun, run_charge, run_open_loop
from lionmpc.studies.estimation.summary import summary_rows, summary_table, targets_text
from lionmpc.studies.p2d.reproduce import _jsonable

STEM = "estimation-summary"


def _write(out: Path, run: EstimationRun) -> None:
    """``<run>.csv``, ``<run>-dense.csv`` and the sidecar ``<run>.json`` (every run: its
    outcome and detail, the samples done and planned, the plating bound; a charge's
    loop sidecar besides), which :func:`load_runs` checks the CSV against."""
    frame_to_csv(run.steps, out / f"{run.name}.csv")
    frame_to_csv(run.dense, out / f"{run.name}-dense.csv")
    side: dict[str, Any] = (run.closed_loop.sidecar() if run.closed_loop is not None
                            else {"outcome": run.health.outcome,
                                  "n_steps_done": run.health.n_steps,
                                  "n_steps_requested": run.n_planned})
    side.update({"detail": run.health.detail, "eta_min_V": run.eta_min,
                 "n_steps_planned": run.n_planned})
    write_text(out / f"{run.name}.json", json.dumps(_jsonable(side), indent=1) + "\n")


def plan(study: EstimationStudy) -> tuple[list[tuple[str, str]], list[str]]:
    """The (estimator, bias) pairs that run and notes on what is skipped (a kind whose
    module is not in this version)."""
    pairs, notes = [], []
    have_bias = bias_kinds()
    for kind in study.estimators:
        if not available(kind):
            notes.append(f"estimator {kind!r}: not available in this version (skipped)")
            continue
        for b in study.bias:
            if b not in have_bias:
                notes.append(f"bias removal {b!r}: not available in this version "
                             f"(skipped; available: {', '.join(have_bias)})")
                continue
            pairs.append((kind, b))
    return pairs, list(dict.fromkeys(notes))


def charge_plan(study: EstimationStudy, pairs: list[tuple[str, str]]
                ) -> list[tuple[str, str, str, float]]:
    """The charges as (case, estimator, bias, guess [%]), in order: per case the
    state-feedback charge (not in ``"plating-nobackoff"``: state feedback has no
    covariance to back off by, so it is the ``"plating"`` one), then each (estimator,
    bias) pair of ``pairs`` (in the plating cases those with ``plating_bias``) from
    ``charge_guesses`` and the ``extra_charges`` guesses of that case and bias."""
    out: list[tuple[str, str, str, float]] = []
    for case in study.charges if "charge" in study.modes else ():
        if study.state_feedback and study.backoff(case):
            out.append((case, STATE, "none", float("nan")))
        for kind, b in pairs:
            if case.startswith("plating") and b not in study.plating_bias:
                continue
            extra = [g for c, bb, g in study.extra_charges
                     if c == case and bb == b and g not in study.charge_guesses]
            out += [(case, kind, b, float(g)) for g in (*study.charge_guesses, *extra)]
    return out


def reproduce_estimation(out: str | Path, progress: Any = False,
                         study: EstimationStudy | None = None) -> dict[str, Any]:
    """Run the study (see the module docstring) into ``out``. Returns ``{"runs": the
    summary rows, "health": [RunHealth], "notes": [...]}``; raises RunInterrupted on
    SIGINT/SIGTERM after writing the runs completed so far and a summary marked
    interrupted."""
    study = study or EstimationStudy()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = study.p2d.cells()
    pairs, notes = plan(study)
    runs: list[EstimationRun] = []
    with InterruptGuard() as guard:
        def add(run: EstimationRun) -> None:
            _write(out, run)
            runs.append(run)
            if guard.requested or run.health.signal_name:
                sig = guard.requested or run.health.signal_name
                _summary(out, study, runs, notes, status=f"INTERRUPTED by {sig}")
                raise RunInterrupted(sig, f"estimation: interrupted by {sig} during "
                                     f"{run.name}")

        try:
            for kind, b in pairs if "open" in study.modes else ():
                for g in study.soc_guesses:
                    add(run_open_loop(study, kind, b, g, cells, guard))
            for case, kind, b, g in charge_plan(study, pairs):
                add(run_charge(study, case, kind, b, g, cells, guard, progress))
        except RunInterrupted:
            raise
        except Exception as err:  # the completed runs' summary, marked failed; re-raised
            _summary(out, study, runs, notes, status=f"FAILED ({type(err).__name__}: "
                     f"{' '.join(str(err).split())[:300]})")
            raise
    rows = _summary(out, study, runs, notes)
    _figures(out, study, runs)
    return {"runs": rows, "health": [r.health for r in runs], "notes": notes}


def _figures(out: Path, study: EstimationStudy, runs: list[EstimationRun]) -> None:
    opened = [r for r in runs if r.mode == "open"]
    if opened:
        plot_estimates(opened, out / "estimation-open.png",
                       f"Open loop: plant at {study.soc0:g} % under 1C pulses, "
                       f"{study.v_noise * 1e3:g} mV voltage noise")
    plot_parameters([r for r in runs if r.estimator != STATE], out /
                    "estimation-parameters.png", _reference(study))
    for case in study.charges:
        group = [r for r in runs if r.mode == "charge" and r.case == case]
        if not group:
            continue
        i_max, head = group[0].I_max, study.case_head(case)
        stem = f"charge-{i_max:.0f}A" if head.startswith("charge") else head
        what = (f" with eta_plating >= {study.plating_eta_min * 1e3:g} mV"
                + ("" if study.backoff(case) else ", no back-off")
                if case.startswith("plating") else "")
        plot_charges(group, out / f"{stem}.png",
                     f"Formulation V at {i_max:.0f} A/m2{what}: state feedback and output "
                     "feedback", float(study.p2d.V_max))
        est = [r for r in group if r.estimator != STATE]
        if est:
            plot_estimates(est, out / f"{stem}-estimates.png",
                           f"Formulation V at {i_max:.0f} A/m2{what}: the estimators in "
                           "the loop")


def _reference(study: EstimationStudy) -> dict[str, tuple[float, float]]:
    """Column -> (plant value, model value) of the parameters a bias removal estimates
    (their labels as :func:`lionmpc.models.p2d.symbolic.parameter_label` writes them)."""
    try:
        from lionmpc.estimation.augment import p2d_voltage_estimator
        from lionmpc.models.p2d.symbolic import parameter_label
    except ImportError:
        return {}
    import inspect

    names = inspect.signature(p2d_voltage_estimator).parameters["parameters"].default
    plant, model = study.p2d.plant.params, study.p2d.model.params
    return {f"Estimator {parameter_label(model, n)}": (float(getattr(plant, n)),
                                                       float(getattr(model, n)))
            for n in names}


def _summary(out: Path, study: EstimationStudy, runs: list[EstimationRun],
             notes: list[str], status: str = "complete") -> list[dict[str, Any]]:
    rows = summary_rows(runs, study.t_settle)
    p2d = study.p2d
    head = "# Estimation study" + ("" if status == "complete" else f" - {status}") + "\n\n"
    text = (head
            + f"Plant {p2d.plant.describe()}; estimator and controller model "
              f"{p2d.model.describe()}.\n\n"
            + f"Plant start: rested at {study.soc0:g} % SOC; initial estimates "
              f"{', '.join(f'{g:g} %' for g in study.soc_guesses)} (open loop), "
              f"{', '.join(f'{g:g} %' for g in study.charge_guesses)} (charges); voltage noise "
              f"{study.v_noise * 1e3:g} mV (std, seed {study.seed}); sampling {p2d.dt:g} s. "
              "Charges: Formulation V to "
              f"{study.soc_stop:g} % SOC at {float(p2d.I_max):.0f} and "
              f"{float(p2d.stress_I_max):.0f} A/m2 (the stress case with the one-step "
              "output correction), and the stress case with the plating margin "
              f"eta_plating >= {study.plating_eta_min * 1e3:g} mV (runs plating*; "
              "'nobackoff': the controller does not back its bounds off by the "
              "estimate's covariance).\n\n"
            + targets_text() + "\n"
            + "## Summary (every number from the run's CSV files)\n\n"
            + summary_table(rows)
            + "\n## How each run ended\n\n"
            + markdown_table(["run", "samples", "outcome", "detail"],
                             [[r.name, r.health.n_steps, r.health.outcome, r.health.detail]
                              for r in runs])
            + ("\n## Not run\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"
               if notes else ""))
    write_text(out / f"{STEM}.md", text)
    write_text(out / f"{STEM}.json", json.dumps(_jsonable(
        {"status": status, "study": study.settings(), "runs": rows, "notes": notes}),
        indent=1) + "\n")
    return rows


def load_runs(folder: str | Path, study: EstimationStudy | None = None
              ) -> list[EstimationRun]:
    """The runs whose files are in ``folder`` (``<run>.csv`` and ``<run>-dense.csv`` with
    the study's run names, e.g. made by separate processes into one folder), in the
    study's order: open loop, then per charge case state feedback and the estimators.
    Identity from the name; a charge's outcome from its ``<run>.json``."""
    import pandas as pd

    from lionmpc.studies._health import RunHealth

    study = study or EstimationStudy()
    folder = Path(folder)
    from lionmpc.studies.estimation.config import CASES

    cases = {study.case_head(c): c for c in CASES}
    runs = []
    for path in sorted(folder.glob("*-dense.csv")):
        name = path.name.removesuffix("-dense.csv")
        parts = name.split("-")
        head = parts[0]
        if (head != "open" and head not in cases) or not (folder / f"{name}.csv").exists():
            continue
        mode, case = ("open", "open") if head == "open" else ("charge", cases[head])
        est, bias, guess = (STATE, "none", float("nan")) if parts[1:] == [STATE] else (
            parts[1], parts[2], float(parts[3].removeprefix("guess")))
        steps = pd.read_csv(folder / f"{name}.csv")
        outcome, detail, data = _outcome(folder / f"{name}.json", len(steps))
        health = RunHealth(name=name, n_steps=len(steps), failed_steps=0, fallback_steps=0,
                           fallback_time_s=0.0, outcome=outcome, detail=detail,
                           controller=mode == "charge")
        I_max = float(study.charge_study(case).I_max) if mode == "charge" else float("nan")
        params = [c for c in steps.columns if c.startswith("Estimator ") and "[" in c
                  and not c.startswith(("Estimator std", "Estimator SOC std",
                                        "Estimator update", "Estimator solve"))]
        runs.append(EstimationRun(name=name, mode=mode, case=case, estimator=est, bias=bias,
                                  soc_guess=guess, steps=steps, dense=pd.read_csv(path),
                                  health=health, I_max=I_max, parameters=params,
                                  eta_min=float(data.get("eta_min_V", 0.0)),
                                  n_planned=int(data.get("n_steps_planned", 0) or 0)))
    order = {"open": 0, "base": 1, "stress": 2, "plating": 3, "plating-nobackoff": 4}
    runs.sort(key=lambda r: (order[r.case], r.estimator != STATE, r.estimator, r.bias,
                             r.soc_guess))
    return runs


def _outcome(side: Path, n_rows: int) -> tuple[str, str, dict[str, Any]]:
    """(outcome, detail, sidecar data) of a run from its ``<run>.json``, checked against
    the ``n_rows`` samples of its CSV: no sidecar, a sample count other than the one
    recorded, or a run that ended "completed" short of its planned length is failed."""
    if not side.exists():
        return "failed", f"no {side.name}: the outcome is unknown", {}
    data = json.loads(side.read_text())
    outcome = {"stop condition": "stop condition", "completed": "completed"}.get(
        data.get("outcome"), "failed")
    detail = str(data.get("detail") or data.get("stop_reason") or f"{n_rows} samples")
    done = data.get("n_steps_done")
    planned = data.get("n_steps_planned") or data.get("n_steps_requested")
    if done is not None and int(done) != n_rows:
        return "failed", (f"truncated: {side.with_suffix('.csv').name} has {n_rows} "
                          f"samples, the run recorded {done}"), data
    if outcome == "completed" and planned and n_rows < int(planned):
        return "failed", f"truncated: {n_rows} of the {planned} planned samples", data
    return outcome, detail, data


def summarize_folder(folder: str | Path, study: EstimationStudy | None = None
                     ) -> list[dict[str, Any]]:
    """Write the summary and figures of the runs in ``folder`` (:func:`load_runs`);
    returns the summary rows."""
    study = study or EstimationStudy()
    runs = load_runs(folder, study)
    rows = _summary(Path(folder), study, runs, [])
    _figures(Path(folder), study, runs)
    return rows
