"""Write the shipped PyBaMM parameter sets (run by hand; needs PyBaMM).

    .venv/bin/python tests/data/generate_pybamm_sets.py [--check]

Converts PyBaMM's ``Chen2020`` (LG M50, NMC811/graphite-SiOx) and ``Marquis2019``
(Kokam LiCoO2/graphite) with :func:`lionmpc.params.pybamm.convert_pybamm` and writes
``src/lionmpc/params/data/chen2020.json`` and ``marquis2019.json``. ``--check`` only
compares the files with a fresh conversion (exit 1 if they differ). The files load
and validate without PyBaMM (``lionmpc.params.load_parameter_set("chen2020")``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lionmpc.params.io import dumps_parameter_set, resolve
from lionmpc.params.pybamm import convert_pybamm

#: shipped name -> (PyBaMM set, title, what the cell is)
SETS = {
    "chen2020": ("Chen2020", "LG M50 cell (PyBaMM Chen2020)",
                 "LG M50 21700 cell, NMC811 / graphite-SiOx, 5 Ah"),
    "marquis2019": ("Marquis2019", "Kokam pouch cell (PyBaMM Marquis2019)",
                    "Kokam SLPB 75106100 pouch cell, LiCoO2 / graphite (Dualfoil data)"),
}


def build(name: str) -> str:
    """The file text of shipped set ``name``."""
    pybamm_name, title, what = SETS[name]
    conv = convert_pybamm(pybamm_name, title=title, repair_ocp=True)
    pset = conv.parameter_set
    pset = type(pset)(kind=pset.kind, params=pset.params, title=title,
                      description=f"{what}. {pset.description}", references=pset.references)
    return dumps_parameter_set(pset)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare, do not write")
    args = parser.parse_args()
    status = 0
    for name in SETS:
        text = build(name)
        path = resolve(name) if name in _shipped() else (
            Path(__file__).resolve().parents[2] / "src/lionmpc/params/data" / f"{name}.json")
        if args.check:
            same = path.exists() and path.read_text(encoding="utf-8") == text
            print(f"{path.name}: {'same' if same else 'DIFFERS'}")
            status |= 0 if same else 1
        else:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path}")
    return status


def _shipped() -> dict[str, str]:
    from lionmpc.params.io import SHIPPED

    return SHIPPED


if __name__ == "__main__":
    sys.exit(main())
