"""reports/paper/README.md: the index of the paper experiment's files, the tables of every condition side
by side, the metric definitions, the setups and the provenance.
"""

from __future__ import annotations

import json

import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.conditions import CONDITIONS
from uwbench.bench.harness.experiment_context import Context
from uwbench.bench.harness.metrics import METRICS, SPHERE_SETS, SPLITS

PAPER_FILES = [  # (files, what, conditions it exists under)
    (["sun_tables_3_4_6.md"], "per-image re-projection of sun_ga strategies 1, 2, 3 on sun2024 (Sun Tables 3, 4, 6)", CONDITIONS),
    (["sun_table7.md"], "every method on sun2024: Average Error, RMSE, Re-projection, train and held-out, beside Sun's Table 7, "
     "plus truth-based errors", CONDITIONS),
    (["sun_table7_tilted.md"], "the same on sun2024-tilted (port tilted 3°): what the axial-port assumption costs", CONDITIONS),
    (["liu_table1.md"], "liu_4d on liu2022-sim: normal and d0, truth / initial / optimized, held-out re-projection (Liu Table 1)",
     CONDITIONS),
    (["liu_fig6.md", "liu_fig6.png", "liu_fig6.csv"], "held-out re-projection vs corner noise (px), against the noisy and "
     "the noise-free corners, median and 10–90 % band over the noise seeds, liu_4d's two readings beside zhang and "
     "refractive_ba, the σ Liu's 0.078 px "
     "implies (Liu Fig. 6; synthetic corners, no images: one condition-free run)", ("clean",)),
    (["liu_fig8.md", "liu_fig8.png", "liu_fig8.csv"], "3D point X/Y/Z errors, max and SD, σ = 1 px, every stereo reading, "
     "beside Liu's printed numbers and the σ that reconciles them (Liu Fig. 8; synthetic points, no images: one "
     "condition-free run)", ("clean",)),
    (["liu_table4.md", "liu_table4_metrics.csv", "liu_table4_spacing.png", "liu_table4_spacing_points.png"], "the ball bar "
     "under water, 10 postures: d1, d2, d_is and their errors per reading, measured from the outlines and from stereo "
     "point clouds, beside Liu's Table 4; VDI/VDE 2634-2 P_F, P_S, SD", CONDITIONS),
    (["sun_fig15_corner_errors.png"], "per-corner error scatter per method (Sun Fig. 15)", CONDITIONS),
    (["sun_ga_convergence.png"], "GA best/mean fitness per generation (Sun Figs. 6, 9, 12)", CONDITIONS),
]
T7_SIDE_BY_SIDE = [("Re-projection train", "train reproj px"), ("Re-projection held-out", "held-out reproj px"),
                   ("normal err deg", "normal err deg"), ("d0 err mm", "d0 err mm")]


def _files_table(conds) -> list[str]:
    lines = ["| what | " + " | ".join(conds) + " |", "| --- |" + " --- |" * len(conds)]
    for files, what, where in PAPER_FILES:
        cells = []
        for c in conds:
            d = "" if c == "clean" else f"{c}/"
            cells.append(", ".join(f"[{f}]({d}{f})" for f in files) if c in where else "—")
        lines.append(f"| {what} | " + " | ".join(cells) + " |")
    return lines


def _table7_side_by_side(result: dict, key: str) -> pd.DataFrame:
    """Sun's Table 7 numbers of every condition in one table (and the paper's, on real photos)."""
    conds = [c for c in CONDITIONS if c in result]
    tabs = {c: result[c]["table7"][key]["table"].set_index("method") for c in conds}
    rows = []
    for m in tabs[conds[0]].index:
        row = {"method": m}
        if "paper Avg/RMSE/Reproj" in tabs[conds[0]].columns:
            row["paper train reproj px (real photos)"] = (tabs[conds[0]].loc[m, "paper Avg/RMSE/Reproj"].split("/")[-1] or "—")
        for col, short in T7_SIDE_BY_SIDE:
            for c in conds:
                row[f"{short} ({c})"] = tabs[c].loc[m, col] if m in tabs[c].index else None
        rows.append(row)
    return pd.DataFrame(rows)


# Each column names its statistic: VDI/VDE 2634-2's SD is the spacing error itself, accepted on its largest
# magnitude; Liu's "SD" is the RMS of his errors; the sample SD is the textbook one.
SPHERE_SIDE_BY_SIDE = [("sphere_spacing_error_mean_abs_mm", "spacing mean |error|"),
                       ("sphere_spacing_error_rms_mm", "spacing RMS (Liu's SD)"),
                       ("sphere_spacing_error_max_mm", "spacing largest |error| (VDI/VDE 2634-2 SD)"),
                       ("sphere_spacing_error_sd_mm", "spacing sample SD (n − 1)"),
                       ("sphere_diameter_error_rms_mm", "diameter RMS (Liu's SD)")]


def _spherebar_side_by_side(result: dict) -> pd.DataFrame | None:
    """Table 4's statistics of every condition in one table: a row per reading and measurement mode."""
    conds = [c for c in CONDITIONS if c in result and result[c].get("table4")]
    if not conds:
        return None
    rows = {}
    for mode, set_name in SPHERE_SETS.items():
        for c in conds:
            df = result[c]["table4"]["metrics"]
            for metric, short in SPHERE_SIDE_BY_SIDE:
                sel = df[(df["metric"] == metric) & (df["view"] == "all") & (df["set"] == set_name)]
                for m, v in zip(sel["method"], sel["value"]):
                    rows.setdefault((m, mode), {"method": m, "measurement": mode})[f"{short} ({c})"] = float(v)
    return pd.DataFrame(list(rows.values()))


def _seeds(seeds) -> str:
    seeds = list(seeds)
    return f"{seeds[0]}–{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2 else ", ".join(map(str, seeds))


def _ratio_cell(value, paper: float) -> float | None:
    """A table cell (a number, or 'median [interval of the median, coverage ≥ 90 %]') over the paper's value."""
    if value is None:
        return None
    try:
        v = float(str(value).split(" ")[0])
    except ValueError:
        return None
    return v / paper


def _magnitude_line(result: dict) -> str:
    """One generated sentence: each row with a paper value, our train re-projection over Sun's, per condition."""
    conds = [c for c in CONDITIONS if c in result]
    tabs = {c: result[c]["table7"]["sun2024"]["table"].set_index("method") for c in conds}
    parts = []
    for m in tabs[conds[0]].index:
        paper = tabs[conds[0]].loc[m].get("paper Avg/RMSE/Reproj", "")
        if not paper:
            continue
        ref = float(paper.split("/")[-1])
        ratios = [f"{c} ×{r:.2g}" for c in conds if (r := _ratio_cell(tabs[c].loc[m, "Re-projection train"], ref)) is not None]
        parts.append(f"{m} " + ", ".join(ratios))
    return ("Our sun2024 train re-projection over Sun's Table 7 (real photos), by row: " + "; ".join(parts) + " (1 = the "
            "paper's magnitude; sun_ga rows: the seeds' median).") if parts else ""


def write_paper_index(ctx: Context, result: dict, prov: dict) -> None:
    """reports/paper/README.md: the index of every condition's files, Table 7 side by side, definitions, setups, provenance."""
    conds = [c for c in CONDITIONS if c in result]
    lines = [
        "# uwbench — the seed papers' tables and figures, regenerated from renders",
        "",
        "Regenerate with `uwbench run paper` (both conditions; `--condition clean` or `--condition tank` for one). Renders "
        "and calibrations are cached; a warm rerun only rescores.",
        "",
        "Conditions: **clean** = noise-free renders of the scenes as their presets define them (the files at the top of this "
        "folder); **tank** = the same scenes, rig, views and seeds imaged under the tank presets' physics (sensor noise, "
        "8-bit JPEG, defocus, forward-scatter PSF, vignetting, a 0.5–1.5 mm board bow, coastal water with lamp "
        "backscatter; files in `tank/`, every table header states the parameters). The papers' numbers are from real "
        "photos; the tables below set ours under both conditions beside them. " + _magnitude_line(result),
        "",
    ] + _files_table(conds) + [
        "",
        "[provenance.json](provenance.json): git SHA, package versions, renderer variant, wall time, every scene's setup and seed.",
        "",
    ]
    for key, label in (("sun2024", "sun2024"), ("sun2024-tilted", "sun2024-tilted (port tilted 3°)")):
        lines += [f"## Sun Table 7 on {label}, every condition (px, deg, mm; train = the 10 calibration images, "
                  f"held-out = 5 more; sun_ga: median [interval of the median, coverage ≥ 90 %] over the GA seeds of its table)", "",
                  report.markdown_table(_table7_side_by_side(result, key), formats={
                      f"{col} ({c})": f for c in CONDITIONS for col, f in report.truth_error_formats(c).items()}), ""]
    bar = _spherebar_side_by_side(result)
    if bar is not None:
        lines += ["## Liu Table 4, the ball bar, every condition and measurement (mm; measured − true over the 10 postures; "
                  "silhouette = outline fit, point_cloud = stereo point cloud)", "",
                  report.markdown_table(bar), ""]
    lines += [
        "## Metric definitions (e = observed − predicted pixel)",
        "",
        "| metric | unit | definition |",
        "| --- | --- | --- |",
    ]
    lines += [f"| {k} | {u} | {d.replace('|', chr(92) + '|')} |" for k, (u, d) in METRICS.items()]
    lines += ["", "Splits of the pixel metrics:", ""] + [f"- **{k}**: {d}" for k, d in SPLITS.items()]
    lines += ["", "## Setups and seeds", "", "| scene | seed | cameras | views (water/air) | distance (mm) | board |", "| --- | --- | --- | --- | --- | --- |"]
    for name, s in prov["setups"].items():
        cams = ", ".join(f"{c['name']} {c['image_size'][0]}×{c['image_size'][1]} tilt {c['tilt_deg']:g}°" for c in s["cameras"])
        b = s["board"]
        lines.append(f"| {name} | {s['seed']} | {cams} | {s['views']['water']}/{s['views']['air']} | "
                     f"{s['views']['distance_mm'][0]:g}–{s['views']['distance_mm'][1]:g} | {b['cols']}×{b['rows']} × {b['square_mm']:g} mm |")
    lines += [
        "", "Synthetic inputs (liu_fig6 corner noise, liu_fig8) are the exact corner projections of the same specs plus "
        f"seeded Gaussian noise (Fig. 6: noise seeds {_seeds(ctx.settings.fig6_seeds)}; Fig. 8: seed 0). The image-noise axis "
        "(noise added to the rendered images before detection) is the built-in sweep `liu-fig6-image`, not part of this "
        "run: Liu's Fig. 6 adds its noise to the corner data. sun_ga in "
        f"Sun's tables: median [interval of the median, coverage ≥ 90 %] over GA seeds (S1, S2: "
        f"{_seeds(ctx.settings.ga_seeds)}; S3: {_seeds(ctx.settings.ga_seeds_s3)}; the convergence figure: seed "
        f"{ctx.settings.ga_seeds[0]}); GA seed 0 elsewhere. The interval is distribution-free (order statistics, binomial "
        "coverage ≥ 90 %); the median is printed to the decade of the interval's half-width.",
        "", "## Provenance", "", "```json",
        json.dumps({k: prov[k] for k in ("git_sha", "git_dirty", "versions", "machine", "wall_s")}, indent=1), "```", "",
    ]
    report.write_text(ctx.out / "README.md", "\n".join(lines))
