"""The report's HTML page and folder: index.html (inline CSS, relative figure paths, one
small inline image check, nothing fetched from anywhere), figures/*.png, evaluation.json /
.md and calibration.json, written to a temporary sibling and then swapped in."""
from __future__ import annotations

import html
import os
from pathlib import Path

from rigcal.app.pipeline.calibration import calibration_document
from rigcal.app.report import Figure, Report, Table
from rigcal.errors import InputError
from rigcal.fileio import atomic_write_bytes, atomic_write_json, atomic_write_text, replaced_folder
from rigcal.rig.evaluation_output import evaluation_document, markdown_tables

# -------------------------------------------------------------------- HTML --

STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
 margin:0;background:#f4f5f7;color:#1d2330;line-height:1.45}
header{background:#1d2330;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:22px} header p{margin:4px 0 0;color:#b8c0cc;font-size:13px}
main{max-width:1180px;margin:0 auto;padding:16px 24px 48px}
section{background:#fff;border-radius:8px;box-shadow:0 1px 3px rgba(0,0,0,.08);
 margin:18px 0;padding:14px 22px}
h2{font-size:17px;margin:6px 0 10px;border-bottom:1px solid #e3e6ea;padding-bottom:6px}
h3{font-size:14px;margin:14px 0 6px}
.verdict li{margin:4px 0}
.figs{display:flex;flex-wrap:wrap;gap:14px}
figure{margin:0;flex:1 1 420px;max-width:560px}
figure img{width:100%;height:auto;border:1px solid #e3e6ea;border-radius:4px}
figcaption{font-size:12px;color:#5a6372;margin-top:4px}
table{border-collapse:collapse;font-size:12.5px;margin:6px 0;font-variant-numeric:tabular-nums}
th,td{border-bottom:1px solid #e3e6ea;padding:3px 8px;text-align:right}
th{background:#f0f2f5;font-weight:600} td:first-child,th:first-child{text-align:left}
tr.flag td{color:#c8372d;font-weight:600}
.note{font-size:12px;color:#5a6372}
.scroll{overflow-x:auto}
"""

SECTIONS = (("evaluation", "Held-out evaluation (Personnaz & Sturm §4.2)"),
            ("residuals", "Residuals of the final calibration"),
            ("positions", "Per-position RMS"),
            ("coverage", "Target coverage of each image"),
            ("rig", "Rig geometry"),
            ("parameters", "Parameters"),
            ("crossval", "Odd/even cross-validation"),
            ("lens", "Lens model over the whole image"),
            ("uncertainty", "Projection uncertainty"))

UNCERTAINTY_NOTE = ("Worst-direction 1σ of projecting a point at the given range, as mrcal "
                    "defines it: the pixel noise (estimated from the residuals) propagated "
                    "through the calibration's solve, the rig frame averaged over the target "
                    "positions, so the camera's pose in the rig counts too (rigcal "
                    "uncertainty prints and maps it at any range; docs/uncertainty.md).")

# A tiny inline check (no network): marks each image loaded / broken in the DOM, so a
# headless browser's --dump-dom shows whether every figure decoded.
IMAGE_CHECK = """<script>
window.addEventListener('load', function () {
  var images = document.images, bad = 0;
  for (var i = 0; i < images.length; i++) {
    var ok = images[i].complete && images[i].naturalWidth > 0;
    images[i].setAttribute('data-loaded', ok ? 'yes' : 'no');
    if (!ok) bad++;
  }
  document.body.setAttribute('data-images', images.length + ' images, ' + bad + ' broken');
});
</script>"""


def _table_html(table: Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in table.header)
    flag = ' class="flag"'
    body = "".join(
        f"<tr{flag if i in table.flagged else ''}>"
        + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>"
        for i, row in enumerate(table.rows))
    note = f'<p class="note">{html.escape(table.note)}</p>' if table.note else ""
    return (f'<h3>{html.escape(table.title)}</h3><div class="scroll"><table '
            f'data-table="{html.escape(table.section)}"><thead><tr>{head}</tr></thead>'
            f"<tbody>{body}</tbody></table></div>{note}")


def _figure_html(figure: Figure) -> str:
    return (f'<figure><img src="figures/{figure.name}.png" alt="{html.escape(figure.caption)}">'
            f"<figcaption>{html.escape(figure.caption)}</figcaption></figure>")


def render_html(report: Report) -> str:
    """index.html: inline CSS, relative figure paths, one small inline image check."""
    evaluation = report.evaluation
    names = evaluation.position_names
    parts = ['<section><h2>Verdict</h2><ul class="verdict">'
             + "".join(f"<li>{html.escape(v)}</li>" for v in report.verdict) + "</ul></section>"]
    for key, title in SECTIONS:
        tables = [t for t in report.tables if t.section == key]
        figs = [f for f in report.figures if f.section == key]
        omitted = [why for section, why in report.omitted if section == key]
        if not tables and not figs and not omitted:
            continue
        body = "".join(f'<p class="note">{html.escape(why)}</p>' for why in omitted)
        if figs:
            body += '<div class="figs">' + "".join(map(_figure_html, figs)) + "</div>"
        body += "".join(map(_table_html, tables))
        if key == "uncertainty":
            body += f'<p class="note">{html.escape(UNCERTAINTY_NOTE)}</p>'
        parts.append(f'<section id="{key}"><h2>{html.escape(title)}</h2>{body}</section>')
    split = evaluation.split
    method = report.final.method if report.final else "none"
    subtitle = (f"{html.escape(report.source)} · cameras {', '.join(evaluation.camera_names)} · "
                f"calibration positions {', '.join(names[j] for j in split.calibration)} · "
                f"held out {', '.join(names[j] for j in split.held_out)} (seed {split.seed}) · "
                f"final calibration: {method} from all {len(report.final_positions)} "
                f"positions")
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(report.title)}</title>"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<style>{STYLE}</style></head><body><header><h1>Rig calibration report</h1>"
            f"<p>{subtitle}</p></header><main>{''.join(parts)}</main>{IMAGE_CHECK}"
            "</body></html>\n")


# ------------------------------------------------------------------- write --

def _write_folder(report: Report, folder: Path) -> None:
    for figure in report.figures:
        atomic_write_bytes(folder / "figures" / f"{figure.name}.png", figure.png)
    atomic_write_json(folder / "evaluation.json",
                      evaluation_document(report.evaluation, source=report.source))
    atomic_write_text(folder / "evaluation.md", markdown_tables(report.evaluation))
    if report.final is not None:
        atomic_write_json(folder / "calibration.json", calibration_document(report.final))
    atomic_write_text(folder / "index.html", render_html(report))


def write_report(report: Report, folder: str | os.PathLike) -> Path:
    """Writes the report folder: built beside it, then swapped in by renames, so an
    interrupted run leaves the previous report whole.  Returns index.html's path."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError("exists and is not a folder", source=str(folder))
    with replaced_folder(folder) as staging:
        _write_folder(report, staging)
    return folder / "index.html"
