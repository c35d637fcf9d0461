"""``lionmpc simulate``: run one P2D protocol and write a CSV and a PNG.

Sign convention: ``--current`` > 0 charges, < 0 discharges [A/m^2].
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``simulate`` subcommand on an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "simulate", help="simulate the P2D cell (CC, CV or CC-CV)",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--protocol", choices=("cc", "cv", "cccv"), default="cccv")
    p.add_argument("--current", type=float, default=63.0,
                   help="applied current density [A/m^2], positive charges (cc, cccv)")
    p.add_argument("--soc0", type=float, default=0.0, help="initial SOC of a rested cell [%%]")
    p.add_argument("--v-max", type=float, default=None,
                   help="upper voltage cut-off [V] (cc; cccv: CV voltage, default 4.2)")
    p.add_argument("--v-min", type=float, default=None, help="lower voltage cut-off [V] (cc)")
    p.add_argument("--i-cut", type=float, default=None,
                   help="end of CV when |I_app| falls below this [A/m^2] (cv, cccv)")
    p.add_argument("--voltage", type=float, default=None, help="CV voltage [V] (cv)")
    p.add_argument("--t-max", type=float, default=7200.0, help="time limit [s]")
    p.add_argument("--dt-out", type=float, default=10.0, help="output interval [s]")
    p.add_argument("--n-points", type=int, default=3,
                   help="interior collocation points per region")
    p.add_argument("--solid", choices=("fast", "full"), default="fast",
                   help="solid diffusion model")
    p.add_argument("--out", type=Path, default=Path("out/simulate"), help="output folder")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the protocol described by ``args``; prints the files written."""
    from lionmpc.models.p2d import (
        P2DCell,
        P2DDiscretization,
        simulate_cc,
        simulate_cccv,
        simulate_cv,
    )

    cell = P2DCell(discretization=P2DDiscretization.uniform(args.n_points, solid=args.solid))
    if args.protocol == "cc":
        sol = simulate_cc(cell, args.current, args.soc0, v_max=args.v_max,
                          v_min=args.v_min, t_max=args.t_max, dt_out=args.dt_out)
    elif args.protocol == "cv":
        if args.voltage is None:
            raise SystemExit("lionmpc simulate: --protocol cv needs --voltage V")
        sol = simulate_cv(cell, args.voltage, args.soc0, i_cut=args.i_cut,
                          t_max=args.t_max, dt_out=args.dt_out)
    else:
        sol = simulate_cccv(cell, args.current, 4.2 if args.v_max is None else args.v_max,
                            args.soc0, i_cut=1.0 if args.i_cut is None else args.i_cut,
                            t_max=args.t_max, dt_out=args.dt_out)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"p2d_{args.protocol}"
    csv = sol.to_csv(out / f"{stem}.csv")
    png = out / f"{stem}.png"
    from lionmpc.plotting import pyplot

    plt = pyplot()

    fig = sol.plot()
    fig.suptitle(f"P2D {args.protocol.upper()}: {sol.reason} at t = {sol.t[-1]:.0f} s")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    print(f"{args.protocol}: {sol.reason} at t = {sol.t[-1]:.1f} s, SOC {sol.SOC[-1]:.2f} %, "
          f"V {sol.V[-1]:.4f} V")
    print(f"wrote {csv}\nwrote {png}")
    return 0
