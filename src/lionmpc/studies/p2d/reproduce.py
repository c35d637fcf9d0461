"""``lionmpc reproduce p2d``: Formulations IV-VI (Figs. 4-6), CC-CV, the 8C stress study,
output feedback and the NMPC-against-CC-CV comparison, written as they complete.

Nothing lost, nothing silent [decisions]:

* each run's CSVs are written as soon as the run completes: the per-step table
  ``<run>.csv`` (closed loops) and the dense plant trajectory ``<run>-dense.csv`` (the
  data every summary number is computed from; a CC-CV run's ``<run>.csv`` is its
  dense trajectory);
* ``p2d-summary.md`` (and ``p2d-summary.json``, full precision, for scripts) list per
  run its failed NMPC steps, fallback steps and time, and how it ended;
* an exception inside the study (e.g. from a solver) writes the completed runs and a
  summary headed "FAILED (incomplete)" naming it, then propagates;
* SIGINT/SIGTERM stop the closed loop in progress at its next step; the completed runs
  and the partial one are written, the summary is headed "INTERRUPTED (incomplete)",
  and :class:`~lionmpc.runtime.RunInterrupted` is raised (exit code 130/143 in the
  CLI);
* every closed loop streams each completed step into ``<out>/records/<run>/``
  (:mod:`lionmpc.control.recording`), so a SIGKILL leaves every completed step on disk;
  ``resume=True`` (``lionmpc reproduce p2d --resume``) continues from there: a finished
  run (completed, SOC stop, or ended by a controller/plant failure) is loaded, not
  recomputed; a killed or interrupted one continues from its last completed step; the
  runs not yet started run normally. CC-CV runs and the CC-CV search have no record:
  they are cheap (< 1 s each) and deterministic, so they simply run again. The figures,
  CSVs and summaries are then written from the runs as usual;
* the study's settings are stored in ``<out>/records/study.json``: resuming with other
  settings (e.g. without ``--quick``) is refused before any computation, naming the
  first setting that differs; without ``resume``, an existing record folder is refused
  (``FileExistsError``) rather than overwritten or mixed with a new run [decision: the
  user moves it away or resumes it; nothing is deleted for them].
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc._validation import frame_to_csv
from lionmpc.control.recording import write_json_atomic
from lionmpc.runtime import InterruptGuard, RunInterrupted
from lionmpc.studies._health import EXIT_CONTROLLER_FAILED, MAX_FAILED_SHARE, RunHealth
from lionmpc.studies._report import write_text
from lionmpc.studies.p2d.cells import C_RATES, FromCell
from lionmpc.studies.p2d.comparison import (
    CCCVSearch,
    fastest_plating_free_cccv,
    plot_cccv_comparison,
    same_limit_text,
    stress_text,
    taper_onset,
)
from lionmpc.studies.p2d.config import P2DStudy
from lionmpc.studies.p2d.report import (
    health_table,
    output_feedback_findings,
    plating_findings,
    plot_charges,
    summary_table,
    timing_table,
    violation_table,
)
from lionmpc.studies.p2d.runs import (
    ChargeRun,
    Progress,
    run_cccv,
    run_nmpc,
    run_nmpc_output_feedback,
)

INTERRUPTED_MARK = "INTERRUPTED (incomplete)"
#: sub-folder of a study's output folder that holds one run record per closed loop
RECORDS = "records"
STUDY_JSON = "study.json"
FAILED_MARK = "FAILED (incomplete)"


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _identity(settings: dict[str, Any]) -> dict[str, Any]:
    """Settings as compared on resume: the cells by their content digest only (the same
    cell from a moved or renamed file is the same cell)."""
    out = dict(settings)
    for key in ("plant", "model"):
        if isinstance(out.get(key), dict):
            out[key] = out[key].get("content_sha256")
    return out


def check_records(out: str | Path, study: P2DStudy, resume: bool) -> Path:
    """Check the run records of a study's output folder ``out`` before any computation;
    returns the records folder ``out/records``.

    Raises:
        FileExistsError: ``out/records`` holds records and ``resume`` is False.
        ValueError: ``resume`` and the records were made with other study settings
            (names the first differing setting, recorded and now).
    """
    records = Path(out) / RECORDS
    held = records.is_dir() and any(records.iterdir())
    if held and not resume:
        raise FileExistsError(
            f"{records} holds the run records of an earlier run; pass --resume "
            "(resume=True) to continue it, or choose another output folder")
    now = _identity(json.loads(json.dumps(_jsonable(study.settings()))))
    path = records / STUDY_JSON
    if held and path.exists():
        before = _identity(json.loads(path.read_text(encoding="utf-8")))
        diff = [k for k in sorted(set(now) | set(before)) if now.get(k) != before.get(k)]
        if diff:
            k = diff[0]
            raise ValueError(
                f"resume: {records} was recorded with other study settings "
                f"({', '.join(diff)}; e.g. {k}: recorded {before.get(k)!r}, now "
                f"{now.get(k)!r}); resume with the same options (e.g. --quick) or "
                "choose another output folder")
    return records


def _source(study: P2DStudy, key: str, name: str) -> str:
    """How a current setting was chosen: the paper's, a C-rate of the plant, or given."""
    v = getattr(study, key)
    if isinstance(v, FromCell):
        if v.basis[1] is not None:
            return f"given as {v.basis[1]:g}C"
        return ("the paper's value" if study.plant.is_paper
                else f"default: {C_RATES[key]:g}C of the plant")
    return f"given as {name}"


def study_header(study: P2DStudy) -> str:
    """The summary header: which cells (plant and controller model, with their
    sources and digests), the windows and current settings with how each was chosen,
    and the numerical settings."""
    s = study
    one_c = s.plant.params.one_c_current

    def amps(key: str) -> str:
        v = float(getattr(s, key))
        return f"{v:.4g} A/m2 ({v / one_c:.3g}C; {_source(s, key, key)})"

    window = ("the plant set's cut-offs" if isinstance(s.V_min, FromCell)
              and isinstance(s.V_max, FromCell) else "given as V_min, V_max")
    model = ("the plant's own set" if s.model.digest == s.plant.digest
             else s.model.describe())
    return (f"Plant cell: {s.plant.describe()}.\n"
            f"Controller model: {model}.\n"
            f"Voltage window {float(s.V_min):g}-{float(s.V_max):g} V "
            f"({window}); current limit {amps('I_max')}; "
            f"stress limit {amps('stress_I_max')}; CC-CV cut-off {amps('i_cut')}; "
            f"SOC 0-100 % from each set's window, charges from SOC {s.soc0:g} %.\n\n"
            f"Plant: {s.plant_solid} solid model (n_r = {s.plant_n_r}); "
            f"controller: {s.model_solid} solid model (n_r = {s.model_n_r});"
            f" {s.n_points} collocation points per region; {s.transcription} "
            f"transcription ({s.solver}, Radau degree {s.collocation_degree}, "
            f"{s.collocation_elements} element(s) per interval); dt = {s.dt:g} s; "
            f"dense plant data every {s.dt / s.substeps:g} s.\n")


class _Writer:
    """Writes each run as it completes and the summary (complete or interrupted)."""

    def __init__(self, out: Path, study: P2DStudy, stem: str, title: str,
                 guard: InterruptGuard, resume: bool = False) -> None:
        self.out, self.study, self.stem, self.title = out, study, stem, title
        self.guard = guard
        self.resume = resume
        self.records = check_records(out, study, resume)
        self.records.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.records / STUDY_JSON, _jsonable(study.settings()))
        self.runs: dict[str, ChargeRun] = {}
        self.current: str = ""

    def loop(self, name: str) -> dict[str, Any]:
        """Keyword arguments of a closed-loop run named ``name``: the guard, its record
        folder and whether to resume it."""
        return {"guard": self.guard, "record": self.records / name, "resume": self.resume}

    def add(self, run: ChargeRun) -> ChargeRun:
        """Write the run's CSVs; raise RunInterrupted if it (or the guard) was stopped
        by a signal."""
        res = run.closed_loop
        if res is not None:
            frame_to_csv(res.to_frame(), self.out / run.per_step_csv)
            if hasattr(res, "sidecar"):  # outcome and stop reason stored with the data
                write_text(self.out / f"{run.name}.json",
                           json.dumps(_jsonable(res.sidecar()), indent=1) + "\n")
        frame_to_csv(run.frame, self.out / run.dense_csv)
        self.runs[run.name] = run
        sig = (run.health.signal_name if run.health is not None else None) \
            or self.guard.requested
        if sig:
            raise RunInterrupted(sig, f"interrupted by {sig} during {run.name}")
        return run

    def health(self) -> list[RunHealth]:
        return [r.health for r in self.runs.values() if r.health is not None]

    def header(self) -> str:
        return study_header(self.study)

    def runs_section(self) -> str:
        runs = list(self.runs.values())
        return ("\n## How each run ended\n\n"
                f"A study fails (`lionmpc reproduce` exit code {EXIT_CONTROLLER_FAILED}) "
                f"when a run's controller failed on more than {MAX_FAILED_SHARE:.0%} of its "
                "steps or a run ended by a failure.\n\n" + health_table(runs)
                + "\n## Charging summary (plant, dense data)\n\n" + summary_table(runs)
                + "\n## Constraint violations in the plant (dense, between samples)\n\n"
                + violation_table(runs, self.study))

    def json(self, status: str, signal_name: str | None = None,
             extra: dict[str, Any] | None = None) -> dict[str, Any]:
        runs = {}
        for name, r in self.runs.items():
            runs[name] = {**r.summary(), "dense_csv": r.dense_csv,
                          "per_step_csv": r.per_step_csv,
                          "current_rule": r.current_rule,
                          "health": r.health.as_dict() if r.health else None}
        return _jsonable({"status": status, "signal": signal_name,
                          "study": self.study.settings(), "runs": runs,
                          **(extra or {})})

    def write(self, body: str, status: str = "complete", signal_name: str | None = None,
              extra: dict[str, Any] | None = None) -> None:
        mark = {"interrupted": INTERRUPTED_MARK, "failed": FAILED_MARK}.get(status)
        text = f"# {self.title}" + (f" - {mark}" if mark else "") + "\n\n"
        if status == "interrupted":
            text += (f"**{INTERRUPTED_MARK}**: stopped by {signal_name} during "
                     f"{self.current or 'the study'}; only the runs below were completed "
                     "(the last one possibly partial, see its outcome). Resume with "
                     "`lionmpc reproduce ... --resume` (same options) for the full study: "
                     f"the runs recorded in {RECORDS}/ continue where they stopped."
                     "\n\n")
        elif status == "failed":
            text += (f"**{FAILED_MARK}**: an error stopped the study during "
                     f"{self.current or 'the study'}: {(extra or {}).get('error')}; only "
                     "the runs below were completed.\n\n")
        text += self.header() + body
        write_text(self.out / f"{self.stem}.md", text)
        write_text(self.out / f"{self.stem}.json",
                   json.dumps(self.json(status, signal_name, extra), indent=1) + "\n")

    def write_interrupted(self, signal_name: str) -> None:
        self.write(self.runs_section(), "interrupted", signal_name)


def _search_json(search: CCCVSearch) -> dict[str, Any]:
    return {"current_A_m2": search.current, "plating_current_A_m2": search.plating_current,
            "bracket_A_m2": list(search.bracket), "tol_A_m2": search.tol,
            "eta_min_V": search.eta_min, "status": search.status,
            "evaluations": [{"I_A_m2": i, "eta_min_V": e} for i, e in search.evaluations],
            "safe_run": search.safe.name if search.safe else None,
            "plating_run": search.plating.name if search.plating else None}


def _comparison(w: _Writer, study: P2DStudy, cells: Any, progress: Progress,
                have: dict[str, ChargeRun]) -> tuple[str, dict[str, Any]]:
    """Run what the comparison still needs (reusing ``have``), write its figure; return
    the markdown section and the JSON part."""
    stress = study.stress()
    need = {
        "formulation-IV": lambda: run_nmpc(study, "IV", progress=progress, cells=cells,
                                           **w.loop("formulation-IV")),
        "formulation-V": lambda: run_nmpc(study, "V", progress=progress, cells=cells,
                                          **w.loop("formulation-V")),
        "cccv": lambda: run_cccv(study, plant_cell=cells[0]),
        "stress-cccv": lambda: run_cccv(stress, "stress-cccv", plant_cell=cells[0]),
        "stress-formulation-V": lambda: run_nmpc(stress, "V", "stress-formulation-V",
                                                 progress, cells=cells,
                                                 **w.loop("stress-formulation-V")),
        "stress-formulation-V-m4": lambda: run_nmpc(
            dataclasses.replace(stress, m_charge=4), "V", "stress-formulation-V-m4",
            progress, cells=cells, **w.loop("stress-formulation-V-m4")),
    }
    for name, make in need.items():
        if name not in have:
            w.current = name
            have[name] = w.add(make())
    w.current = "the plating-free CC-CV search"
    search = fastest_plating_free_cccv(study, cells[0], guard=w.guard)
    for run in (search.safe, search.plating):
        if run is not None:
            w.add(run)
    iv, v, cccv = have["formulation-IV"], have["formulation-V"], have["cccv"]
    stress_runs = [r for r in (search.safe, have["stress-cccv"],
                               have["stress-formulation-V"], have["stress-formulation-V-m4"])
                   if r is not None]
    plot_cccv_comparison([cccv, iv, v], stress_runs, w.out / "cccv-comparison.png", study)
    text = ("\n## NMPC against CC-CV at equal safety (figure: cccv-comparison.png)\n\n"
            + same_limit_text(cccv, iv, v, study) + "\n"
            + stress_text(search, have["stress-cccv"], have["stress-formulation-V"],
                          have["stress-formulation-V-m4"], study))
    onset = taper_onset(iv, study.I_max)
    extra = {"cccv_search": _search_json(search),
             "taper_onset_IV": dataclasses.asdict(onset) if onset else None}
    return text, extra


def _guarded(out: Path, study: P2DStudy, stem: str, title: str, body: Any,
             resume: bool = False) -> dict:
    out = Path(out)
    with InterruptGuard() as guard:
        w = _Writer(out, study, stem, title, guard, resume)
        try:
            return body(w)
        except RunInterrupted as err:
            w.write_interrupted(err.signal_name)
            raise RunInterrupted(err.signal_name, f"{title}: interrupted by "
                                 f"{err.signal_name} during {w.current}",
                                 partial=w.json("interrupted", err.signal_name)) from None
        except Exception as err:  # written as failed, then raised unchanged
            with contextlib.suppress(Exception):  # never mask the error itself
                w.write(w.runs_section(), "failed",
                        extra={"error": f"{type(err).__name__}: {err}"})
            raise


def stress_figure(study: P2DStudy) -> str:
    """File name of the stress study's figure (``stress-168A.png`` for the paper)."""
    return f"stress-{float(study.stress_I_max):.0f}A.png"


#: the setpoint's step down of Formulation VI (:func:`voltage_setpoint`) [s]
STEP_DOWN_S = (1800.0, 2400.0)


def unreachable_step_note(run: ChargeRun, study: P2DStudy) -> str:
    """A note when the data show the setpoint's step down (1800-2400 s) was unreachable:
    the applied current at its lower bound 0 and the plant voltage still above the
    setpoint on at least half of the steps there ("" otherwise, or for a short run)."""
    res = run.closed_loop
    if res is None or not res.n_steps:
        return ""
    t, u = res.t, res.u[:, 0]
    v, sp = res.output("V"), res.setpoint[:, 0]
    seg = (t >= STEP_DOWN_S[0]) & (t < STEP_DOWN_S[1])
    if not seg.any():
        return ""
    idle = seg & (u <= 1e-3 * float(study.I_max)) & (v > sp)
    if idle.sum() < 0.5 * seg.sum():
        return ""
    return (f" (the step down to {sp[seg][0]:.3f} V at {STEP_DOWN_S[0]:.0f} s is "
            f"unreachable with I_app >= 0: on {int(idle.sum())} of {int(seg.sum())} steps "
            f"until {STEP_DOWN_S[1]:.0f} s the current is 0 and the plant voltage "
            f"relaxes from above, min {float(np.min(v[seg] - sp[seg])) * 1e3:+.1f} mV "
            "from the setpoint)")


def reproduce_p2d(out: Path, progress: Progress = True, study: P2DStudy | None = None,
                  resume: bool = False) -> dict:
    """Figs. 4-6, the stress study, output feedback and the CC-CV comparison into ``out``:
    CSVs per run (per step and dense), ``p2d-summary.md``/``.json``, ``p2d-timing.md``,
    figures, and the run records ``out/records/<run>/`` (``resume``: continue them, see
    the module docstring). Returns ``{"runs": name -> summary, "health": [RunHealth],
    "rms_VI_V", "timing", "cccv_search"}``; raises RunInterrupted (after writing) on
    SIGINT/SIGTERM.
    """
    study = study or P2DStudy()
    return _guarded(out, study, "p2d-summary", "P2D NMPC studies",
                    lambda w: _reproduce_p2d(w, study, progress), resume)


def _reproduce_p2d(w: _Writer, study: P2DStudy, progress: Progress) -> dict:
    cells = study.cells()
    runs: dict[str, ChargeRun] = {}
    for form in ("IV", "V", "VI"):
        w.current = f"formulation-{form}"
        n = round(study.vi_duration / study.dt) if form == "VI" else None
        runs[form] = w.add(run_nmpc(study, form, progress=progress, cells=cells, n_steps=n,
                                    **w.loop(w.current)))
    w.current = "cccv"
    cccv = w.add(run_cccv(study, plant_cell=cells[0]))
    stress = study.stress()
    stress_m4 = dataclasses.replace(stress, m_charge=4)
    w.current = "stress-cccv"
    stress_runs = [w.add(run_cccv(stress, "stress-cccv", plant_cell=cells[0]))]
    for st, form, name in ((stress, "IV", "stress-formulation-IV"),
                           (stress, "V", "stress-formulation-V"),
                           (stress_m4, "IV", "stress-formulation-IV-m4"),
                           (stress_m4, "V", "stress-formulation-V-m4")):
        w.current = name
        stress_runs.append(w.add(run_nmpc(st, form, name, progress, cells=cells,
                                          time_sim_call=False, **w.loop(name))))
    w.current = "formulation-IV-ekf"
    ekf_run, soc_hat = run_nmpc_output_feedback(study, cells=cells, progress=progress,
                                                **w.loop(w.current))
    w.add(ekf_run)
    have = {r.name: r for r in (runs["IV"], runs["V"], cccv, *stress_runs)}
    comp_text, comp_json = _comparison(w, study, cells, progress, have)

    one_c = study.plant.params.one_c_current
    plot_charges([runs["IV"], cccv], w.out / "fig4-formulation-IV-vs-cccv.png",
                 f"Formulation IV (SOC tracking, {study.V_min:g}-{study.V_max:g} V) vs "
                 f"CC-CV, {study.I_max:.4g} A/m2", study)
    plot_charges([runs["V"], runs["IV"], cccv], w.out / "fig5-formulation-V-plating.png",
                 f"Formulation V (plus eta_plating >= {study.eta_min * 1e3:g} mV) vs IV "
                 "and CC-CV", study)
    plot_charges([runs["VI"]], w.out / "fig6-formulation-VI-servo.png",
                 "Formulation VI: voltage servo tracking", study)
    plot_charges(stress_runs, w.out / stress_figure(study),
                 f"Stress study: I_max = {study.stress_I_max:.4g} A/m2 "
                 f"({study.stress_I_max / one_c:.3g}C)", stress)
    plot_charges([runs["IV"], ekf_run], w.out / "output-feedback-ekf.png",
                 "Formulation IV: full state feedback vs EKF on the voltage (SOC guess 20 %)",
                 study)
    est_err = soc_hat - ekf_run.closed_loop.output("SOC")
    vi = runs["VI"].closed_loop
    err = vi.output("V") - vi.setpoint[:, 0]
    rms_vi = float(np.sqrt(np.mean(err[10:] ** 2))) if len(err) > 10 else float("nan")
    body = (w.runs_section()
            + (f"\nFormulation VI voltage tracking RMS error (from t = 300 s): "
               f"{rms_vi * 1e3:.1f} mV{unreachable_step_note(runs['VI'], study)}\n"
               if np.isfinite(rms_vi) else "")
            + comp_text
            + plating_findings(cccv, runs["IV"], stress_runs, study)
            + output_feedback_findings(ekf_run, est_err, runs["IV"], study))
    w.current = "writing the summary"
    w.write(body, extra={"rms_VI_V": rms_vi, **comp_json})
    write_text(w.out / "p2d-timing.md", "# P2D NMPC timing (this machine; paper Table III)\n\n"
               + f"Plant cell: {study.plant.describe()}.\n\n" + timing_table(runs))
    return {"runs": {r.name: r.summary() for r in w.runs.values()}, "health": w.health(),
            "rms_VI_V": rms_vi, "timing": {k: r.closed_loop.timing() for k, r in runs.items()},
            "cccv_search": comp_json["cccv_search"]}


def reproduce_cccv_comparison(out: Path, progress: Progress = True,
                              study: P2DStudy | None = None, resume: bool = False) -> dict:
    """The NMPC-against-CC-CV comparison alone (a part of :func:`reproduce_p2d`):
    Formulations IV and V at ``I_max``, CC-CV at ``I_max`` and ``stress_I_max``,
    Formulation V at ``stress_I_max`` (m = 1 and m = p = 4) and the plating-free CC-CV
    search. Writes the runs' CSVs, ``cccv-comparison.md``/``.json`` and
    ``cccv-comparison.png``, and the run records (``resume`` as in
    :func:`reproduce_p2d`). Returns ``{"runs", "health", "cccv_search"}``."""
    study = study or P2DStudy()

    def body(w: _Writer) -> dict:
        text, extra = _comparison(w, study, study.cells(), progress, {})
        w.current = "writing the summary"
        w.write(w.runs_section() + text, extra=extra)
        return {"runs": {r.name: r.summary() for r in w.runs.values()},
                "health": w.health(), "cccv_search": extra["cccv_search"]}

    return _guarded(out, study, "cccv-comparison", "NMPC against CC-CV at equal safety",
                    body, resume)
