"""``uwbench run peers``: AquaCal against refractive_ba, zhang and the truth on the shared-plane rigs.

Two conditions on each shared-plane preset (aquacal-2cam, aquacal-4cam):
- rendered: the preset rendered and detected (``uwbench detect``), every method calibrated on all
  its views, scored on an independent held-out capture of the same rig (pipeline._heldout_spec:
  5 underwater views, the next scene seed), as Sun's Table 7 is;
- corner noise: the exact corners of the same spec plus i.i.d. N(0, sigma^2) per coordinate
  (scenes.synthetic) for each noise seed, the held-out capture likewise, so the methods' spread over
  seeds is measured without the renderer.
Per run one value per metric (PEER_METRICS: per-camera rows aggregated as stated there); the noisy
condition's cells are the median [10th-90th percentile] over the seeds. AquaCal is an optional
package: without it its rows say so and the other methods still run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from uwbench.bench.harness import report

PEER = "aquacal"
NOT_INSTALLED = "not installed (pip install -e '.[peers]')"


@dataclass(frozen=True)
class PeersSetup:
    presets: tuple[str, ...] = ("aquacal-2cam", "aquacal-4cam")
    scale: float = 1.0  # the presets' own 1280 x 960: AquaCal's intrinsics degrade at half resolution (docs/methods.md)
    water: int | None = None  # None: the preset's views (12 underwater, 10 in air)
    air: int | None = None
    noise_px: float = 0.2
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    methods: tuple[str, ...] = (PEER, "refractive_ba", "zhang")


# zhang is the pinhole rig calibrated on the underwater views: what ignoring the plane costs.
METHOD_OPTIONS = {"zhang": {"set": "water"}}

# column -> (metric, set, split, aggregate over the per-camera rows, unit, what the column means)
PEER_METRICS = {
    "normal err": ("normal_angle_deg", "-", "-", "mean", "deg", "angle to the true port normal, mean over the cameras"),
    "d0 err": ("d0_error_mm", "-", "-", "mean_abs", "mm", "|estimated − true d0|, mean over the cameras"),
    "baseline err": ("baseline_error_mm", "-", "-", "mean_abs", "mm",
                     "|estimated − true distance| from the reference camera, mean over the other cameras"),
    "baseline dir err": ("baseline_angle_deg", "-", "-", "mean", "deg",
                         "angle between the estimated and true baseline directions (reference camera's frame), "
                         "mean over the other cameras"),
    "held-out reproj": ("reprojection_px", "water", "held_out_capture", "mean", "px",
                        "mean ‖e‖ over every corner of the held-out capture, poses re-estimated with the cameras fixed"),
    "3D err": ("points3d_mean_mm", "water", "held_out", "mean", "mm",
               "mean ‖X_est − X_true‖ of the held-out capture's corners triangulated from every camera that saw them"),
}


def _condition(noise_px: float | None) -> str:
    return "rendered" if noise_px is None else f"corner noise {noise_px:g} px"


def run_values(df: pd.DataFrame) -> dict:
    """One run's metric rows (bench.harness.metrics.score) -> {column: value} of PEER_METRICS (NaN where absent)."""
    g = df[df["view"] == "all"]
    out = {}
    for col, (metric, set_name, split, how, _, _) in PEER_METRICS.items():
        v = g[(g["metric"] == metric) & (g["set"] == set_name) & (g["split"] == split)]["value"].to_numpy(float)
        out[col] = float(np.mean(np.abs(v) if how == "mean_abs" else v)) if len(v) else np.nan
    return out


def _spread(values) -> str:
    """'median [p10–p90]' over seeds (numpy's linear interpolation); '(n/N seeds)' when some runs failed."""
    values = list(values)
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return "—"
    lo, med, hi = np.percentile(v, [10, 50, 90])
    n = "" if len(v) == len(values) else f" ({len(v)}/{len(values)} seeds)"
    return f"{_num(med)} [{_num(lo)}–{_num(hi)}]{n}"


def _num(x: float) -> str:
    # Errors span 1e-4 (the truth's floor) to tens of mm (zhang): 3 significant digits, not fixed decimals.
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def summary_tables(runs: pd.DataFrame, setup: PeersSetup, installed: bool) -> dict[str, pd.DataFrame]:
    """{condition: table} from the per-run frame (one row per scene, condition, seed, method)."""
    cols = list(PEER_METRICS) + ["runtime"]
    order = list(setup.methods) + ["truth"]
    tables = {}
    for cond in (_condition(None), _condition(setup.noise_px)):
        rows = []
        for scene_name in dict.fromkeys(runs["scene_preset"]):
            for m in order:
                r = runs[(runs["scene_preset"] == scene_name) & (runs["condition"] == cond) & (runs["method"] == m)]
                row = {"scene": scene_name, "method": m}
                if m == PEER and not installed:
                    row.update(dict.fromkeys(cols, NOT_INSTALLED))
                    rows.append(row)
                    continue
                if not len(r):
                    continue
                ok = r[r["converged"]]
                if not len(ok):
                    row.update(dict.fromkeys(cols, "did not converge: " + str(r["reason"].iloc[0])))
                    rows.append(row)
                    continue
                for c in cols:
                    vals = r[c].where(r["converged"]).tolist()
                    if m == "truth" and c == "runtime":
                        row[c] = "—"
                    elif cond == "rendered":
                        row[c] = _num(vals[0]) if np.isfinite(vals[0]) else "—"
                    else:
                        row[c] = _spread(vals)
                rows.append(row)
        tables[cond] = pd.DataFrame(rows)
    return tables


def _specs(setup: PeersSetup):
    from uwbench.bench.harness.pipeline import preset_spec

    views = {k: v for k, v in (("water", setup.water), ("air", setup.air)) if v is not None}
    return [preset_spec(preset, scale=setup.scale, **views) for preset in setup.presets]


def peers(ctx, setup: PeersSetup = PeersSetup()) -> dict:
    """The runs, the tables and the figure of ``uwbench run peers`` (written to ctx.out)."""
    import uwbench.methods as method_registry
    from uwbench.bench.harness.metrics import score
    from uwbench.bench.harness.oracle import truth_calibration
    from uwbench.bench.harness.pipeline import _heldout_spec, scene, write_observations
    from uwbench.scenes.synthetic import synthetic_capture

    installed = PEER in method_registry.available()
    run_methods = [m for m in setup.methods if m != PEER or installed]
    # (preset, condition, seed) -> (scene label, observations path, truth, (held-out obs path, held-out truth))
    data = {}
    for spec in _specs(setup):
        sc = scene(ctx, spec, heldout=True)
        data[(spec.name, _condition(None), None)] = (spec.name, sc["obs"], sc["truth"], sc["heldout"])
        for seed in setup.seeds:
            label = f"{spec.name}-corner{setup.noise_px:g}-s{seed}"
            truth, obs = synthetic_capture(spec, setup.noise_px, seed=seed)
            h_truth, h_obs = synthetic_capture(_heldout_spec(spec), setup.noise_px, seed=seed)
            p = write_observations(obs, ctx.root / "synthetic" / f"{label}.json")
            hp = write_observations(h_obs, ctx.root / "synthetic" / f"{label}-heldout.json")
            data[(spec.name, _condition(setup.noise_px), seed)] = (label, p, truth, (hp, h_truth))
    jobs = {(*key, m): (m, d[1], METHOD_OPTIONS.get(m, {})) for key, d in data.items() for m in run_methods}
    calibs = ctx.calibrate(jobs, "peers calibrations")
    frames, rows = [], []
    for key, (label, obs, truth, heldout) in data.items():
        preset, cond, seed = key
        cands = {m: calibs[(*key, m)] for m in run_methods} | {"truth": truth_calibration(truth, obs)}
        for m, c in cands.items():
            df = score(c, obs, truth, scene=label, method=m, heldout=heldout)
            frames.append(df.assign(scene_preset=preset, condition=cond, seed=seed))
            rows.append({"scene_preset": preset, "scene": label, "condition": cond, "seed": seed, "method": m,
                         "converged": bool(c.converged), "reason": c.reason or "", **run_values(df),
                         "runtime": float(c.runtime_s) if m != "truth" else np.nan})
    runs = pd.DataFrame(rows)
    metrics = pd.concat(frames, ignore_index=True)
    tables = summary_tables(runs, setup, installed)
    ctx.out.mkdir(parents=True, exist_ok=True)
    report.write_text(ctx.out / "peers.csv", runs.to_csv(index=False))
    report.write_text(ctx.out / "peers_metrics.csv", metrics.to_csv(index=False))
    plot_peers(runs, setup, ctx.out / "peers.png")
    text = report.header("AquaCal vs refractive_ba vs zhang on the shared-plane rigs", _notes(setup, installed))
    for cond, tab in tables.items():
        text += f"## {cond}\n\n" + report.markdown_table(tab) + "\n"
    report.write_text(ctx.out / "peers.md", text)
    return {"runs": runs, "metrics": metrics, "tables": tables, "setup": setup, "installed": installed}


def _notes(setup: PeersSetup, installed: bool) -> list[str]:
    specs = _specs(setup)
    s = specs[0]
    seeds = ", ".join(map(str, setup.seeds))
    return [
        f"Scenes: {', '.join(f'`{sp.name}` ({len(sp.cameras)} cameras)' for sp in specs)}: one air|water plane tilted 3°, "
        f"no glass; {s.cameras[0].image_size[0]}×{s.cameras[0].image_size[1]} px (scale {setup.scale:g}), "
        f"{s.views.water} underwater + {s.views.air} in-air views, scene seed {s.seed}.",
        "rendered: rendered and detected (`uwbench detect`, default detector); every method calibrates on all views. "
        f"corner noise {setup.noise_px:g} px: the exact corners of the same spec plus N(0, {setup.noise_px:g}²) px per "
        f"coordinate, noise seeds {seeds}; cells are median [10–90 %] over the seeds.",
        f"Split: held-out = an independent capture of the same rig (5 underwater views, scene seed {s.seed + 1}; rendered "
        "and detected, or exact + the same noise), poses re-estimated with each calibrated rig fixed; it is also what the "
        "3D error triangulates.",
        "Methods: aquacal (the AquaCal package's stages 2–3, intrinsics from the in-air views, plane tilt estimated"
        + ("" if installed else f"; {NOT_INSTALLED}, so its rows are empty")
        + "); refractive_ba (our joint bundle adjustment, air + water views, per-camera ports); zhang (OpenCV pinhole rig "
        "on the underwater views: no plane, so no normal or d0); truth (the true rig on the same corners: the floor).",
        "Units: " + "; ".join(f"{c} ({u}): {d}" for c, (_, _, _, _, u, d) in PEER_METRICS.items())
        + "; runtime (s): the calibration's own wall time (one single-threaded Dask worker per run; a cached run keeps the "
        "time of the run that made it).",
    ]


def plot_peers(runs: pd.DataFrame, setup: PeersSetup, path: Path) -> None:
    """One panel per metric: methods along x; each noise seed a dot, the rendered run a diamond; one colour per scene."""
    plt = report._plt()
    cols = list(PEER_METRICS) + ["runtime"]
    methods = [m for m in list(setup.methods) + ["truth"] if m in set(runs["method"])]
    scenes = list(dict.fromkeys(runs["scene_preset"]))
    fig, axes = plt.subplots(1, len(cols), figsize=(2.6 * len(cols), 3.8), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, c in zip(axes[0], cols):
        unit = "s" if c == "runtime" else PEER_METRICS[c][4]
        for si, sc in enumerate(scenes):
            for mi, m in enumerate(methods):
                r = runs[(runs["scene_preset"] == sc) & (runs["method"] == m) & runs["converged"]]
                x0 = mi + (si - (len(scenes) - 1) / 2) * 0.25
                for cond, marker, size in ((_condition(setup.noise_px), "o", 14), (_condition(None), "D", 36)):
                    v = r[r["condition"] == cond][c].to_numpy(float)
                    v = v[np.isfinite(v) & (v > 0)]  # log axis: the truth's exact zeros are left out
                    jitter = np.linspace(-0.06, 0.06, len(v)) if len(v) > 1 else np.zeros(len(v))
                    ax.scatter(x0 + jitter, v, s=size, marker=marker, color=colours[si % len(colours)],
                               edgecolors="k" if marker == "D" else "none", linewidths=0.6,
                               label=f"{sc} ({cond})" if c == cols[0] and mi == 0 else None)
        ax.set_yscale("log")
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=8)
        ax.set_title(f"{c} ({unit})", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.legend(loc="lower center", ncol=max(1, 2 * len(scenes)), fontsize=8, bbox_to_anchor=(0.5, -0.08))
    fig.suptitle(f"Shared-plane rigs: rendered (◆) and corner noise {setup.noise_px:g} px, seeds "
                 f"{', '.join(map(str, setup.seeds))} (●)", fontsize=10)
    fig.subplots_adjust(wspace=0.45, bottom=0.25)
    report.save_figure(fig, path)


def write_peers_index(ctx, result: dict, prov: dict) -> None:
    """reports/peers/README.md: the files, both tables, the definitions, split, seeds and provenance."""
    import json

    setup = result["setup"]
    lines = [
        "# uwbench — AquaCal vs refractive_ba vs zhang on the shared-plane rigs",
        "",
        "Regenerate with `uwbench run peers` (renders and calibrations are cached; a warm rerun only rescores). "
        f"This run's wall time: {prov['wall_s']:.0f} s.",
        "",
        "| file | what |",
        "| --- | --- |",
        "| [peers.md](peers.md) | the tables below with their notes |",
        "| [peers.csv](peers.csv) | one row per run: scene, condition, noise seed, method, converged, every column of the tables |",
        "| [peers_metrics.csv](peers_metrics.csv) | every metric row of every run (bench.harness.metrics, per camera and view), with condition and seed |",
        "| [peers.png](peers.png) | per metric, each method's runs: the rendered run (◆) and each noise seed (●), one colour per scene |",
        "| [provenance.json](provenance.json) | git SHA, package versions, renderer variant, wall time, every scene's setup and seed |",
        "",
    ]
    lines += [f"- {n}" for n in _notes(setup, result["installed"])] + [""]
    for cond, tab in result["tables"].items():
        lines += [f"## {cond}", "", report.markdown_table(tab)]
    lines += ["## Setups and seeds", "", "| scene | seed | cameras | views (water/air) | distance (mm) |", "| --- | --- | --- | --- | --- |"]
    for name, s in prov["setups"].items():
        lines.append(f"| {name} | {s['seed']} | {len(s['cameras'])} × {s['cameras'][0]['image_size'][0]}×"
                     f"{s['cameras'][0]['image_size'][1]} | {s['views']['water']}/{s['views']['air']} | "
                     f"{s['views']['distance_mm'][0]:g}–{s['views']['distance_mm'][1]:g} |")
    lines += ["", f"Noise condition: the same setups without rendering (scenes.synthetic), noise seeds "
                  f"{', '.join(map(str, setup.seeds))}.", "", "## Provenance", "", "```json",
              json.dumps({k: prov[k] for k in ("git_sha", "git_dirty", "versions", "machine", "wall_s")}, indent=1), "```", ""]
    report.write_text(ctx.out / "README.md", "\n".join(lines))
