"""One self-contained HTML report per run (`report.html` in the run's output folder): the verdict, every figure
with its threshold and status, the inputs and their fingerprints, the plots (embedded as data: URIs), warnings,
what to do next, provenance. No scripts, no network, no external files: it opens anywhere, also offline.

Standard library only (runs wherever the workbench runs; the box does not need it)."""
from __future__ import annotations

import base64
import datetime as _dt
import html
import os
from pathlib import Path

_CSS = """
body{font:15px/1.45 system-ui,sans-serif;margin:2em auto;max-width:72em;padding:0 1em;color:#222}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
.verdict{display:inline-block;font-weight:700;font-size:1.3em;padding:.2em .7em;border-radius:.3em;color:#fff}
.PASS,.OK,.ok{background:#2e7d32} .WARN,.warn{background:#ef6c00} .FAIL,.fail,.ERROR{background:#c62828}
.NOT_VALIDATED,.INFO,.info{background:#546e7a}
table{border-collapse:collapse;margin:.5em 0} td,th{border:1px solid #ddd;padding:.25em .6em;text-align:left;
vertical-align:top} th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.status{color:#fff;border-radius:.2em;padding:0 .4em;font-size:.9em}
figure{margin:1em 0} img{max-width:100%;border:1px solid #ddd} figcaption{font-size:.9em;color:#555}
code{font-size:.92em} ul{margin:.3em 0}
"""


def _e(x) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _num(v) -> str:
    if isinstance(v, bool) or v is None:
        return _e(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    return _e(v)


def image_data_uri(path) -> str:
    """A PNG/JPEG/SVG file as a data: URI (the report embeds its images)."""
    p = Path(path)
    kind = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}.get(
        p.suffix.lower(), "application/octet-stream")
    return f"data:{kind};base64," + base64.b64encode(p.read_bytes()).decode("ascii")


def render(*, title: str, command: str, verdict: str, summary: str = "", figures=(), inputs=(), images=(),
           warnings=(), next_steps=(), provenance: dict | None = None, links=(), tables=()) -> str:
    """The report's HTML text.

    figures: [{name, value, unit?, threshold?, status?, camera?, reason?}]; inputs: [{kind?, path, sha256?}];
    images: [path or (path, caption)] (missing files are listed as missing, not dropped silently);
    links: [(label, relative href)]; tables: [(heading, [column names], [[cells]])].
    """
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
           f"<h1>{_e(title)}</h1>", f"<p><code>{_e(command)}</code></p>",
           f'<p>verdict: <span id="verdict" class="verdict {_e(verdict)}">{_e(verdict)}</span></p>']
    if summary:
        out.append(f'<p id="summary">{_e(summary)}</p>')
    if warnings:
        out.append('<h2>Warnings</h2><ul id="warnings">' + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul>")
    if next_steps:
        out.append('<h2>What to do next</h2><ul id="next">' + "".join(f"<li>{_e(s)}</li>" for s in next_steps)
                   + "</ul>")
    if figures:
        out.append('<h2>Figures</h2><table id="figures"><tr><th>figure</th><th>camera</th><th>value</th>'
                   "<th>unit</th><th>threshold</th><th>status</th><th>why</th></tr>")
        for f in figures:
            st = f.get("status")
            thr = f.get("threshold")
            if isinstance(thr, dict):
                thr = ", ".join(f"{k} {_num(v)}" for k, v in thr.items())
            badge = "" if st is None else f'<span class="status {_e(st)}">{_e(st)}</span>'
            out.append(f"<tr><td>{_e(f.get('name'))}</td><td>{_e(f.get('camera', ''))}</td>"
                       f"<td class=num>{_num(f.get('value'))}</td><td>{_e(f.get('unit', ''))}</td>"
                       f"<td>{_num(thr) if not isinstance(thr, str) else _e(thr)}</td>"
                       f"<td>{badge}</td><td>{_e(f.get('reason', ''))}</td></tr>")
        out.append("</table>")
    for heading, cols, rows in tables:
        out.append(f"<h2>{_e(heading)}</h2><table><tr>" + "".join(f"<th>{_e(c)}</th>" for c in cols) + "</tr>")
        out += ["<tr>" + "".join(f"<td>{_num(c)}</td>" for c in r) + "</tr>" for r in rows]
        out.append("</table>")
    if images:
        out.append("<h2>Plots</h2>")
        for im in images:
            path, caption = (im, Path(im).name) if not isinstance(im, (tuple, list)) else im
            if Path(path).is_file():
                out.append(f'<figure><img src="{image_data_uri(path)}" alt="{_e(caption)}">'
                           f"<figcaption>{_e(caption)}</figcaption></figure>")
            else:
                out.append(f"<p>plot {_e(caption)}: not written ({_e(path)} is missing)</p>")
    if links:
        out.append('<h2>Reports</h2><ul id="links">' + "".join(
            f'<li><a href="{_e(href)}">{_e(label)}</a></li>' for label, href in links) + "</ul>")
    if inputs:
        out.append('<h2>Inputs</h2><table id="inputs"><tr><th>kind</th><th>path</th><th>SHA-256</th></tr>')
        out += [f"<tr><td>{_e(i.get('kind', ''))}</td><td>{_e(i.get('path', ''))}</td>"
                f"<td><code>{_e(i.get('sha256', ''))}</code></td></tr>" for i in inputs]
        out.append("</table>")
    prov = dict(provenance or {})
    prov.setdefault("written_utc", _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    out.append('<h2>Provenance</h2><table id="provenance">' + "".join(
        f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in prov.items()) + "</table>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def write_report(path, **fields) -> Path:
    """Write `render(**fields)` to `path` atomically (the software version is added to the provenance)."""
    from bubblebox_core import __version__
    from bubblebox_core.atomic import atomic_write_text

    prov = {"software": f"bubblebox {__version__}", **(fields.pop("provenance", None) or {})}
    return atomic_write_text(os.fspath(path), render(provenance=prov, **fields))


def file_input(path, kind: str = "file") -> dict:
    """{kind, path, sha256} of a file (sha256 None for a folder, a spec string or a missing file)."""
    import hashlib

    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"file_input: expected one path, got {type(path).__name__}")
    p = Path(path)
    sha = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None
    return {"kind": kind, "path": str(p), "sha256": sha}
