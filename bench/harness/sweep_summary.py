"""A sweep's summary.csv and figures, from its rows."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING

from uwbench.bench.harness.sweep_crlb import UNSIGNED
from uwbench.bench.harness.sweep_efficiency import efficiency_markdown, efficiency_table
from uwbench.bench.harness.sweep_file import Sweep
from uwbench.bench.harness.sweep_rows import axis_dtypes

if TYPE_CHECKING:
    # pandas is imported only by the client's reading, summary and figures (never by a worker).
    import pandas as pd


# The figures: (file stem, title, metric, set, split); cameras are averaged.
FIGURES = [
    ("held_out_reprojection", "held-out re-projection (px, mean ‖e‖)", "reprojection_px", "water", "held_out"),
    ("normal_error", "port normal error (deg)", "normal_angle_deg", "-", "-"),
    ("d0_error", "d0 error (mm, estimated − true)", "d0_error_mm", "-", "-"),
    ("baseline_error", "stereo baseline error (mm, estimated − true)", "baseline_error_mm", "-", "-"),
]
# Metrics named like this get a figure too when a method reports them (the sphere-bar target).
EXTRA_FIGURE_PATTERN = re.compile(r"sphere|spacing")


def _axis_columns(sweep: Sweep) -> list[str]:
    return [a.key for a in sweep.axes]


def write_summary(rows: pd.DataFrame, sweep: Sweep, path: Path) -> pd.DataFrame:
    """Per (method, axis values, metric, set, split, camera): seeds, converged seeds, median, 10/90 %, mean."""
    from uwbench.bench.harness.report import write_text

    keys = ["method"] + _axis_columns(sweep) + ["metric", "unit", "set", "split", "camera"]
    conv = rows[rows["metric"] == "converged"].groupby(keys[: 1 + len(sweep.axes)], dropna=False, sort=False)["value"]
    vals = rows[rows["metric"] != "converged"].groupby(keys, dropna=False, sort=False)["value"]
    # pandas' grouped quantile (linear interpolation, as Series.quantile), not one Series.quantile per
    # group: ~2 s for a 35-task sweep's 1355 groups that way. Its interpolation may differ from
    # Series.quantile's in the last bit (measured: at most 2e-16 relative).
    s = vals.agg(["count", "median"]).set_axis(["n", "median"], axis=1)
    s["p10"], s["p90"], s["mean"] = vals.quantile(0.1), vals.quantile(0.9), vals.mean()
    s = s.reset_index()
    c = conv.agg(seeds="count", converged_seeds="sum").reset_index()
    c["converged_seeds"] = c["converged_seeds"].astype(int)
    s = c.merge(s, on=keys[: 1 + len(sweep.axes)], how="left")
    # The metrics with a Cramér-Rao bound or a reported std get their efficiency and coverage beside them.
    eff = efficiency_table(rows, sweep)
    s = s.merge(eff.drop(columns="note"), on=keys, how="left")
    write_text(path, s.to_csv(index=False))
    write_text(path.with_suffix(".md"), efficiency_markdown(eff, sweep))
    return s


def _figure_metrics(rows: pd.DataFrame) -> list[tuple]:
    present = set(rows["metric"])
    figs = [f for f in FIGURES if f[2] in present]
    figs += [(m, m, m, None, None) for m in sorted(present) if EXTRA_FIGURE_PATTERN.search(m)]
    return figs


def _x_values(values: list, dtype: str) -> tuple[dict, list[str] | None]:
    """Positions on the x axis: the numbers themselves, or 0..n-1 with labels for other values."""
    if dtype in ("int64", "float64"):
        return {v: float(v) for v in values}, None
    return {v: float(i) for i, v in enumerate(values)}, [str(v) for v in values]


def plot_sweep(rows: pd.DataFrame, sweep: Sweep, out: Path) -> list[Path]:
    """One figure per metric of interest: median per method vs the first varying axis, 10-90 % band over seeds.

    Further varying axes make one panel per combination of their values. A method the axis does
    not apply to (another method's option) is a dashed line at its median.
    """
    from uwbench.bench.harness.report import _plt, save_figure

    varying = [a for a in sweep.axes if len(a.values) > 1]
    if not varying or rows.empty:
        return []
    dtypes = axis_dtypes(sweep.axes)
    x_axis, panel_axes = varying[0], varying[1:]
    order = [json.dumps(v) if dtypes[x_axis.key] == "json" else v for v in x_axis.values]
    pos, labels = _x_values(order, dtypes[x_axis.key])
    panels = [dict(zip([a.key for a in panel_axes], vals)) for vals in itertools.product(*[a.values for a in panel_axes])] \
        if sweep.mode == "grid" else [{}]
    plt = _plt()
    written = []
    for stem, title, metric, set_name, split in _figure_metrics(rows):
        sel = rows[(rows["metric"] == metric) & rows["converged"]]
        if set_name is not None:
            sel = sel[(sel["set"] == set_name) & (sel["split"] == split)]
        if sel.empty:
            continue
        per_task = sel.groupby(["task", "method"] + [a.key for a in varying], dropna=False, sort=False)[["value", "crlb"]] \
            .mean().reset_index()
        fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.2), squeeze=False)
        for ax, panel in zip(axes[0], panels):
            d = per_task
            for k, v in panel.items():
                d = d[d[k].isna() | (d[k] == (json.dumps(v) if dtypes[k] == "json" else v))]
            for m in sweep.methods:
                g = d[d["method"] == m]
                if g.empty:
                    continue
                color = f"C{sweep.methods.index(m) % 10}"  # one colour per method in every panel and figure
                if g[x_axis.key].isna().all():
                    ax.axhline(float(g["value"].median()), color=color, ls="--", lw=1, label=f"{m} (not swept)")
                    continue
                q = g.groupby(x_axis.key, sort=False)["value"].agg(
                    med="median", lo=lambda v: v.quantile(0.1), hi=lambda v: v.quantile(0.9)).reset_index()
                q["x"] = q[x_axis.key].map(pos)
                q = q.sort_values("x")
                ax.plot(q["x"], q["med"], marker="o", color=color, label=m)
                ax.fill_between(q["x"], q["lo"], q["hi"], color=color, alpha=0.15, lw=0)
            _plot_bound(ax, d, x_axis.key, pos, metric not in UNSIGNED)
            if labels:
                ax.set_xticks(list(pos.values()), labels, rotation=15)
            ax.set_xlabel(x_axis.key)
            ax.set_ylabel(title)
            if metric == "reprojection_px" and (d["value"] > 0).all():
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if panel:
                ax.set_title(", ".join(f"{k} = {v}" for k, v in panel.items()), fontsize=9)
        axes[0][0].legend(fontsize=7)
        n_seeds = len(sweep.seeds)
        fig.suptitle(f"sweep {sweep.name} on {sweep.scene} ({sweep.source}): median over {n_seeds} seed(s), band 10–90 %")
        path = out / f"{stem}.png"
        save_figure(fig, path)
        written.append(path)
    return written


def _plot_bound(ax, d: pd.DataFrame, x_key: str, pos: dict, signed: bool) -> None:
    """The Cramér-Rao bound's sigma against the x axis, a dashed black line (and its negative for a
    signed error), where the rows have one (synthetic sweeps; cameras averaged as the values are)."""
    b = d[d["crlb"].notna() & d[x_key].notna()]
    if b.empty:
        return
    q = b.groupby(x_key, sort=False)["crlb"].median().reset_index()
    q["x"] = q[x_key].map(pos)
    q = q.sort_values("x")
    ax.plot(q["x"], q["crlb"], color="k", ls="--", lw=1.2, label="CRLB σ")
    if signed:
        ax.plot(q["x"], -q["crlb"], color="k", ls="--", lw=1.2, label="_CRLB -σ")
