"""Assembling one self-contained HTML page: plotly's JavaScript inline, figures, tables.

The page loads no file and no URL: plotly.js is embedded once in ``<head>`` (what
``include_plotlyjs=True`` does per figure), each figure's JSON sits in a
``<script type="application/json">`` element and is drawn by ``Plotly.newPlot``, PNGs
are embedded as ``data:`` URIs. So ``report.html`` opens offline, can be mailed, and
its figure data can be read back by a parser (the tests do).
"""

from __future__ import annotations

import base64
import html
import json
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lionmpc.report.figures import plotly_modules

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;
max-width:1200px;padding:0 16px 40px;color:#222}
h1{font-size:1.6em;border-bottom:2px solid #1f77b4;padding-bottom:4px}
h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ccc}
h3{font-size:1.05em}
table{border-collapse:collapse;font-size:0.86em;margin:8px 0}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#f2f5f9}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.note{color:#555;font-size:0.9em}
.bad{color:#b00020;font-weight:600}
.good{color:#1b7f2a}
.figure{border:1px solid #e2e2e2;margin:8px 0}
pre{background:#f6f6f6;padding:8px;overflow-x:auto;font-size:0.8em}
img{max-width:100%}
nav a{margin-right:12px}
"""


def esc(text: Any) -> str:
    """HTML-escaped ``str(text)``."""
    return html.escape(str(text), quote=True)


def fmt(value: Any) -> str:
    """A table cell's text: floats with 5 significant digits, NaN as "never"/"-"."""
    if isinstance(value, bool) or value is None:
        return "-" if value is None else str(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        v = float(value)
        if not np.isfinite(v):
            return "n/a" if np.isnan(v) else str(v)
        return f"{v:.5g}"
    return str(value)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]], cls: str = "") -> str:
    """An HTML table (cells through :func:`fmt`; numbers right-aligned)."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = []
        for c in row:
            num = isinstance(c, int | float | np.integer | np.floating) and not isinstance(
                c, bool)
            cells.append(f"<td{' class=num' if num else ''}>{esc(fmt(c))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<table class='{cls}'><thead><tr>{head}</tr></thead><tbody>"
            + "".join(body) + "</tbody></table>")


def key_value_table(items: Mapping[str, Any]) -> str:
    """Two columns: key, value."""
    return table(["quantity", "value"], [[k, v] for k, v in items.items()])


def flatten(obj: Any, prefix: str = "", max_list: int = 8) -> dict[str, str]:
    """A nested configuration as ``{"a.b": "value"}``; long lists as a count and range."""
    out: dict[str, str] = {}
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k), max_list))
        if not obj and prefix:
            out[prefix] = "{}"
        return out
    if isinstance(obj, list | tuple) and len(obj) > max_list:
        vals = np.asarray([v for v in obj if isinstance(v, int | float)], dtype=float)
        rng = (f", {vals.min():.6g} to {vals.max():.6g}" if vals.size == len(obj) and vals.size
               else "")
        out[prefix] = f"{len(obj)} values{rng}"
        return out
    out[prefix] = json.dumps(obj) if isinstance(obj, list | tuple) else str(obj)
    return out


def software_versions() -> dict[str, str]:
    """Versions of lionmpc, CasADi, NumPy, Python and plotly of this process."""
    from lionmpc.control.recording import versions

    v = dict(versions())
    try:
        import plotly

        v["plotly"] = plotly.__version__
    except ImportError:  # pragma: no cover - plotly_modules() raised first
        v["plotly"] = "missing"
    v.setdefault("python", platform.python_version())
    return v


def versions_section(recorded: Mapping[str, Mapping[str, str]] | None = None) -> str:
    """The software-versions table: this report's, and those recorded with each run."""
    now = software_versions()
    rec = {k: v for k, v in (recorded or {}).items() if v}
    names = list(now) + [n for r in rec.values() for n in r if n not in now]
    header = ["package", "this report"] + [f"recorded with {k}" for k in rec]
    rows = [[n, now.get(n, "-")] + [r.get(n, "-") for r in rec.values()]
            for n in dict.fromkeys(names)]
    return "<h2 id='versions'>Software versions</h2>" + table(header, rows)


class Page:
    """An HTML page being assembled: ``add`` HTML, ``figure`` plotly figures, ``write``."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.parts: list[str] = []
        self.n_figures = 0

    def add(self, fragment: str) -> None:
        """Append raw HTML."""
        self.parts.append(fragment)

    def heading(self, text: str, level: int = 2, anchor: str | None = None) -> None:
        """Append a heading (escaped)."""
        aid = f" id='{esc(anchor)}'" if anchor else ""
        self.parts.append(f"<h{level}{aid}>{esc(text)}</h{level}>")

    def para(self, text: str, cls: str = "") -> None:
        """Append a paragraph (escaped)."""
        self.parts.append(f"<p class='{cls}'>{esc(text)}</p>")

    def figure(self, fig: Any, name: str) -> None:
        """Append a plotly figure (its JSON in a script element, drawn on load)."""
        self.n_figures += 1
        fid = f"plotly-figure-{self.n_figures}"
        js = fig.to_json(validate=False).replace("</", "<\\/")
        self.parts.append(
            f"<div class='figure' id='{fid}' data-name='{esc(name)}'></div>"
            f"<script type='application/json' class='plotly-figure' id='{fid}-json' "
            f"data-name='{esc(name)}'>{js}</script>")

    def image(self, path: Path, caption: str) -> None:
        """Append a PNG file, embedded as a data URI."""
        data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
        self.parts.append(f"<figure><img alt='{esc(caption)}' src='data:image/png;base64,"
                          f"{data}'><figcaption class='note'>{esc(caption)}</figcaption>"
                          "</figure>")

    def render(self) -> str:
        """The whole page."""
        plotly_modules()
        from plotly.offline import get_plotlyjs

        draw = ("<script>document.querySelectorAll('script.plotly-figure').forEach("
                "function(s){var f=JSON.parse(s.textContent);var id=s.id.slice(0,-5);"
                "Plotly.newPlot(id,f.data,f.layout,{responsive:true,displaylogo:false});"
                "});</script>")
        return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
                f"<title>{esc(self.title)}</title><style>{CSS}</style>"
                f"<script type='text/javascript'>{get_plotlyjs()}</script></head><body>"
                f"<h1>{esc(self.title)}</h1>" + "\n".join(self.parts) + draw
                + "</body></html>\n")

    def write(self, path: str | Path) -> Path:
        """Render and write to ``path`` (folders created); returns the path."""
        path = Path(path)
        text = self.render()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
        return path
