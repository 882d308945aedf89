"""The cruise's summary: one row per dive (sequence) from its summary.json, the cruise totals, a plot of the
flux and bubble counts per dive, and report.html linking every dive's report. Written atomically into the
batch's output folder (`cruise-summary.json` last)."""
from __future__ import annotations

from pathlib import Path

from bubblebox_cal.reconstruction.outputs import to_jsonable
from bubblebox_core.atomic import atomic_write_bytes, atomic_write_json

CRUISE_FORMAT = "bubblebox-cruise-summary"
CRUISE_VERSION = 1
DIVE_FIELDS = ("frames", "duration_s", "count", "count_stereo", "count_monocular", "total_volume_m3",
               "mean_equivalent_diameter_m", "mean_rise_speed_m_s", "flux_m3_s", "flux_ml_min")


def dive_row(name: str, summary: dict, folder: str) -> dict:
    """A dive's row: its name, folder (relative to the cruise output), the figures of DIVE_FIELDS, its flags."""
    row = {"sequence": name, "folder": folder}
    row.update({k: summary.get(k) for k in DIVE_FIELDS})
    row["flags"] = list(summary.get("flags", []))
    return row


def cruise_document(rows: list[dict], *, bundle: dict, batch: dict, skipped: list) -> dict:
    """cruise-summary.json's document: the per-dive table and the totals (the flux over the cruise is the
    crossing volume of all dives over their summed duration)."""
    dur = sum(r["duration_s"] or 0.0 for r in rows)
    vol_crossing = sum((r["flux_m3_s"] or 0.0) * (r["duration_s"] or 0.0) for r in rows)
    totals = {"sequences": len(rows), "frames": sum(r["frames"] or 0 for r in rows), "duration_s": dur,
              "count": sum(r["count"] or 0 for r in rows),
              "total_volume_m3": sum(r["total_volume_m3"] or 0.0 for r in rows),
              "flux_m3_s": vol_crossing / dur if dur > 0 else None,
              "flux_ml_min": vol_crossing / dur * 6e7 if dur > 0 else None,
              "sequences_flagged": sum(bool(r["flags"]) for r in rows)}
    return {"format": CRUISE_FORMAT, "version": CRUISE_VERSION, "bundle": bundle, "dives": rows, "totals": totals,
            "skipped": [{"folder": str(p), "reason": why} for p, why in skipped], "batch": batch}


def dives_figure(rows: list[dict]):
    """Flux (mL/min) and bubble count per dive, as two bar charts."""
    from bubblebox_cal.reconstruction import plots as P

    names = [r["sequence"] for r in rows]
    fig = P._figure((max(8.0, 0.5 * len(rows) + 3), 6))
    a, b = fig.subplots(2, 1, sharex=True)
    a.bar(names, [r["flux_ml_min"] or 0.0 for r in rows], color="#1565c0")
    a.set_ylabel("gas flux (mL/min)")
    a.set_title("per dive")
    b.bar(names, [r["count"] or 0 for r in rows], color="#6d4c41")
    b.set_ylabel("bubbles")
    b.tick_params(axis="x", rotation=45)
    fig.tight_layout()
    return fig


def write_cruise(out, doc: dict, *, plots: bool = True) -> dict:
    """cruise-dives.png (with `plots`), report.html and cruise-summary.json (last) in `out`."""
    import sys

    from bubblebox_core.html_report import write_report

    out = Path(out)
    written = {}
    rows = doc["dives"]
    if plots and rows:
        from bubblebox_cal.reconstruction import plots as P

        written["cruise-dives.png"] = atomic_write_bytes(out / "cruise-dives.png", P.png_bytes(dives_figure(rows)))
        doc["plots"] = ["cruise-dives.png"]
    flags = [f"{r['sequence']}: {f}" for r in rows for f in r["flags"]]
    flags += [f"skipped {s['folder']}: {s['reason']}" for s in doc["skipped"]]
    t = doc["totals"]
    cols = ["sequence", "frames", "duration (s)", "bubbles", "stereo", "total volume (mL)", "mean diameter (mm)",
            "mean rise (m/s)", "flux (mL/min)", "flags"]
    table = [[r["sequence"], r["frames"], r["duration_s"], r["count"], r["count_stereo"],
              None if r["total_volume_m3"] is None else r["total_volume_m3"] * 1e6,
              None if r["mean_equivalent_diameter_m"] is None else r["mean_equivalent_diameter_m"] * 1e3,
              r["mean_rise_speed_m_s"], r["flux_ml_min"], len(r["flags"])] for r in rows]
    b = doc.get("bundle") or {}
    written["report.html"] = write_report(
        out / "report.html", title="cruise reconstruction", command=" ".join(sys.argv),
        verdict="WARN" if flags else "PASS",
        summary=f"{t['sequences']} sequences, {t['frames']} frames, {t['count']} bubbles, cruise flux "
                f"{t['flux_ml_min'] or 0:.4g} mL/min",
        figures=[{"name": "sequences", "value": t["sequences"]}, {"name": "frames", "value": t["frames"]},
                 {"name": "bubbles", "value": t["count"]},
                 {"name": "total volume", "value": t["total_volume_m3"] * 1e6, "unit": "mL"},
                 {"name": "cruise gas flux", "value": t["flux_ml_min"], "unit": "mL/min"},
                 {"name": "sequences flagged", "value": t["sequences_flagged"]}],
        tables=[("Dives", cols, table)], images=[out / n for n in doc.get("plots", [])],
        links=[(f"{r['sequence']} report", f"{r['folder']}/report.html") for r in rows],
        warnings=flags, inputs=[{"kind": "bundle", "path": b.get("path", ""), "sha256": b.get("sha256")}] if b else [],
        next_steps=["open a flagged dive's report: its flags name what to check"] if flags else
        ["compare the dives' flux and size distributions (each dive's report.html)"],
        provenance={"bundle_id": b.get("bundle_id", ""), "bundle verdict": b.get("verdict", "")})
    written["cruise-summary.json"] = atomic_write_json(out / "cruise-summary.json", to_jsonable(doc))
    return written
