"""Sun et al. 2024's tables regenerated from renders: Tables 3, 4 and 6 (per-image re-projection of the GA
strategies), Table 7 (every method, train and held-out) and the figures beside them (Figs. 6/9/12, 15).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from uwbench.bench.harness import report
from uwbench.bench.harness.conditions import condition_note
from uwbench.bench.harness.experiment_context import MONO_METHODS, Context, condition_title
from uwbench.bench.harness.metrics import score, summary
from uwbench.bench.harness.oracle import truth_calibration
from uwbench.methods.calibration import Calibration
from uwbench.methods.observations import load_observations

# The seed papers' own numbers, for the tables beside ours.
SUN_TABLE3 = [4.2749, 6.8761, 7.3536, 6.5965, 9.1818, 9.9528, 1.7927, 8.0620, 12.3986, 20.9183]
SUN_TABLE4 = [2.8960, 1.6936, 1.9811, 3.3712, 5.0023, 2.7538, 4.3243, 3.9146, 0.4683, 0.3065]
SUN_TABLE6 = [0.1776, 0.1513, 0.1737, 0.1772, 0.1939, 0.2168, 0.1965, 0.2381, 0.2184, 0.2146]
SUN_TABLE7 = {"li_efl": (0.1544, 0.4213, 0.2590), "bashar_linear": (0.2047, 0.4166, 0.3276), "sun_ga": (0.1264, 0.2285, 0.1958)}


TABLE7_OPTIONS = {"zhang": {"set": "water"}, "liu_4d": {"held_out": ""}}
# sun_ga is a random algorithm: its rows are the median [min–max] over these GA seeds, each run with
# the paper's protocol and operators (sun_ga's defaults, stated here so the tables say what ran).
SUN_GA_SEEDS = (0, 1, 2, 3, 4)
SUN_GA_OPTIONS = {"operators": "paper", "final_extrinsics": "none"}


def _spread(values) -> str:
    """'median [min–max]' of a GA row's values over the seeds (— when none); '(n/N seeds)' when some are missing."""
    values = list(values)
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return "—"
    n = "" if len(v) == len(values) else f" ({len(v)}/{len(values)} seeds)"
    return f"{np.median(v):.4f} [{v.min():.4f}–{v.max():.4f}]{n}"


def _per_image(c: Calibration, key: str = "per_image_reprojection_px") -> dict[int, float]:
    """sun_ga's per-image numbers from ``extra`` (JSON keys are strings after the cache); none for a run
    that did not converge (a board placed inside the glass, which Sun's Eq. 10 still solves, scores 1e21 px)."""
    return {int(k): float(v) for k, v in c.extra.get(key, {}).items() if v is not None} if c.converged else {}


def sun_per_image_table(runs: dict, truth: dict | None = None, seeds=SUN_GA_SEEDS, refit: dict | None = None) -> pd.DataFrame:
    """Tables 3, 4, 6 from ``runs[(strategy, seed)]``: per image the median [min–max] over the GA seeds of
    sun_ga's own per-image error (extra), the GA's t_z, beside the paper's; ``refit[seed]``: strategy 3's
    per-image errors with the poses re-fitted (sun_ga.refit_per_image), a column of ours."""
    n = max(len(_per_image(c)) for c in runs.values())
    true_tz = [v["camera_from_board"]["cam0"]["t"][2] for v in truth["sets"]["water"]] if truth else [None] * n
    rows = []
    for i in range(n):
        row = {"image": i + 1, "t_z true (mm)": true_tz[i]}
        for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
            row[f"S{k} ours"] = _spread(_per_image(runs[(k, s)]).get(i) for s in seeds)
            if k != 3:
                row[f"S{k} GA t_z (mm)"] = _spread(_per_image(runs[(k, s)], "per_image_tz_mm").get(i) for s in seeds)
            row[f"S{k} paper"] = paper[i] if i < len(paper) else None
        if refit is not None:
            row["S3 re-fit (ours)"] = _spread(refit[s].get(i) for s in seeds)
        rows.append(row)
    avg = {"image": "Average", "t_z true (mm)": None}
    for k, paper in ((1, SUN_TABLE3), (2, SUN_TABLE4), (3, SUN_TABLE6)):
        avg[f"S{k} ours"] = _spread(np.mean(list(_per_image(runs[(k, s)]).values())) if _per_image(runs[(k, s)]) else None
                                    for s in seeds)
        if k != 3:
            avg[f"S{k} GA t_z (mm)"] = None
        avg[f"S{k} paper"] = float(np.mean(paper))
    if refit is not None:
        avg["S3 re-fit (ours)"] = _spread(np.mean(list(refit[s].values())) if refit[s] else None for s in seeds)
    return pd.DataFrame(rows + [avg])


def sun_ga_jobs(obs, strategies=(1, 2, 3), seeds=SUN_GA_SEEDS) -> dict:
    """The sun_ga runs of Tables 3/4/6/7: SUN_GA_OPTIONS per strategy and seed."""
    return {(k, s): ("sun_ga", obs, {"strategy": k, "seed": s, **SUN_GA_OPTIONS}) for k in strategies for s in seeds}


def _sun_ga_settings_note(c: Calibration) -> str:
    ga = c.extra.get("ga", {})
    return (f"protocol {c.extra.get('protocol', '?')}; operators '{ga.get('operators')}' (tournament {ga.get('tournament_k')}, "
            f"crossover p {ga.get('crossover_prob')}, mutation p {ga.get('mutation_prob')}), population {ga.get('population')}")


def sun_tables(ctx: Context, sun: dict) -> dict:
    from uwbench.methods.sun_ga import refit_per_image

    runs = ctx.calibrate(sun_ga_jobs(sun["obs"]), "sun_ga strategies x GA seeds")
    # Our re-fit column: the same strategy-3 runs with final_extrinsics=lsq's poses, computed here
    # (least squares on the GA's result) rather than by running each GA again.
    obs = load_observations(sun["obs"])
    refit = {s: refit_per_image(runs[(3, s)], obs) for s in SUN_GA_SEEDS}
    df = sun_per_image_table(runs, sun["truth"], refit=refit)
    times = {k: float(np.median([runs[(k, s)].runtime_s for s in SUN_GA_SEEDS])) for k in (1, 2, 3)}
    rejected = [f"S{k} seed {s}" for (k, s), c in runs.items() if not c.converged]
    bounds = runs[(1, SUN_GA_SEEDS[0])].extra.get("translation_bounds_mm", {})
    text = report.header(
        "Sun et al. 2024, Tables 3, 4 and 6 — per-image re-projection error of the GA strategies" + condition_title(ctx),
        [
            condition_note(sun["spec"], ctx.condition),
            f"Scene `{sun['spec'].name}` (rendered, 1920×1080, 10 underwater images, corners detected by `uwbench detect`); "
            f"seed {sun['spec'].seed}. Calibrated on all 10 images (train), as the paper; images in capture order, as the "
            "paper (its Table 5: pairs at ~540, ~750, ~720, ~570, ~330 mm, not sorted), `t_z true` is each image's true board depth.",
            "Value: mean ‖e‖ over the 54 corners of each image (px), e = detected − predicted, under Sun's protocol: each "
            "image with its own GA extrinsics and the final refraction parameters (strategies 2, 3: the last image's); "
            "read from sun_ga's `extra.per_image_reprojection_px`.",
            f"Each cell: median [min–max] over GA seeds {', '.join(map(str, SUN_GA_SEEDS))}; Average: the same over the "
            "seeds' ten-image means. GA: " + _sun_ga_settings_note(runs[(3, SUN_GA_SEEDS[0])]) + ".",
            "S1: all images at once, 2000 generations; S2: one image at a time, 500 generations; S3: as S2 from "
            "zhang's underwater extrinsics ×(1 ± 0.5). S1, S2 translation bounds ±"
            f"{bounds.get('limit') or 0:.0f} mm ({bounds.get('source', '?')}; the paper's ±500 mm cannot hold the "
            "farthest boards), `GA t_z` = the GA's board depth per image. Paper columns: its Tables 3, 4, 6 (real photos).",
            "S3 re-fit (ours, not the paper's protocol): every image's extrinsics re-fitted by least squares with the final "
            "refraction parameters fixed (`--opt final_extrinsics=lsq`).",
            "Runtime (s, median over seeds, this machine): " + ", ".join(f"S{k} {t:.1f}" for k, t in times.items())
            + (" (the runs calibrated in lockstep: each its own time plus its share, by individuals × corners, of the "
               "batched fitness calls; strategy 1 scores ten images per individual)"
               if any("lockstep" in c.extra for c in runs.values()) else "") + ".",
            "Runs that did not converge, left out of the spreads ('n/5 seeds'): a corner the flat-port model cannot map "
            "(a board placed inside the glass, which Sun's Eq. 10 still solves, at up to 1e21 px): "
            + (", ".join(map(str, rejected)) or "none") + ".",
        ],
    )
    report.write_text(ctx.out / "sun_tables_3_4_6.md", text + report.markdown_table(df, floatfmt=".4f"))
    report.plot_ga_convergence({f"s{k}": runs[(k, SUN_GA_SEEDS[0])] for k in (1, 2, 3)}, ctx.out / "sun_ga_convergence.png")
    return runs


def _table7(ctx: Context, sc: dict, label: str, paper: bool) -> tuple[pd.DataFrame, dict]:
    obs = sc["obs"]
    jobs = {m: (m, obs, TABLE7_OPTIONS.get(m, {})) for m in MONO_METHODS if m != "sun_ga"}
    jobs |= {("sun_ga", s): j for (k, s), j in sun_ga_jobs(obs, strategies=(3,)).items()}
    runs = ctx.calibrate(jobs, f"table 7 {label}")
    truth = truth_calibration(sc["truth"], obs)
    frames = {m: score(c, obs, sc["truth"], scene=label, method=m, heldout=sc["heldout"])
              for m, c in runs.items() if isinstance(m, str)}
    frames["truth"] = score(truth, obs, sc["truth"], scene=label, method="truth", heldout=sc["heldout"])
    ga_frames = [score(runs[("sun_ga", s)], obs, sc["truth"], scene=label, method="sun_ga", heldout=sc["heldout"])
                 for s in SUN_GA_SEEDS]
    df = pd.concat(list(frames.values()) + ga_frames, ignore_index=True)
    order = [m for m in MONO_METHODS] + ["truth"]
    tab = []
    for m in order:
        per_seed = ga_frames if m == "sun_ga" else [frames[m]]

        def g(metric, split, set_name="water", camera=None, per_seed=per_seed, m=m):
            vals = []
            for f in per_seed:
                v = summary(f, metric, set_name, split, camera)
                vals.append(float(v.iloc[0]) if len(v) else None)
            if m != "sun_ga":
                return vals[0]
            return _spread(vals)

        conv = [float(f.loc[f["metric"] == "converged", "value"].iloc[0]) == 1.0 for f in per_seed]
        row = {"method": "sun_ga (strategy 3)" if m == "sun_ga" else m, "converged": all(conv)}
        for split, tag in (("train", "train"), ("held_out_capture", "held-out")):
            row[f"Average Error {tag}"] = g("average_px", split)
            row[f"RMSE {tag}"] = g("rmse_px", split)
            row[f"Re-projection {tag}"] = g("reprojection_px", split)
            if split == "train":
                row["Re-projection train (poses re-fit)"] = g("reprojection_px", "train_refit")
        if paper:
            p = SUN_TABLE7.get(m)
            row["paper Avg/RMSE/Reproj"] = "/".join(f"{v:.4f}" for v in p) if p else ""
        row["normal err deg"] = g("normal_angle_deg", None, "-")
        row["d0 err mm"] = g("d0_error_mm", None, "-")
        row["fx err px"] = g("fx_error_px", None, "-")
        row["pose t err mm"] = g("translation_error_mm", "train", "water")
        tab.append(row)
    named = {m: c for m, c in runs.items() if isinstance(m, str)}
    named["sun_ga"] = runs[("sun_ga", SUN_GA_SEEDS[0])]
    named["truth"] = truth
    return df, {"table": pd.DataFrame(tab), "runs": named}


def sun_table7(ctx: Context, sun: dict, tilted: dict) -> dict:
    out = {}
    for sc, name, key, paper in ((sun, "sun_table7.md", "sun2024", True), (tilted, "sun_table7_tilted.md", "sun2024-tilted", False)):
        label = sc["spec"].name
        df, res = _table7(ctx, sc, label, paper)
        port = sc["spec"].cameras[0].port
        text = report.header(
            f"Sun et al. 2024, Table 7 format — {label}" + (" (port tilted 3°: what the axial assumption costs)" if not paper else "")
            + condition_title(ctx),
            [
                condition_note(sc["spec"], ctx.condition),
                f"Scene `{label}`: 1920×1080, 10 underwater + 10 in-air views (rendered, detected), seed {sc['spec'].seed}; "
                f"true port: tilt {sc['spec'].cameras[0].tilt_deg:g}°, d0 {port.d0_mm:g} mm, t {port.t_mm:g} mm, "
                f"n_glass {port.n_glass:g}, n_water {port.n_water:g}. Priors given to the methods: n_glass {sc['spec'].priors.n_glass:g}, "
                f"t {sc['spec'].priors.t_mm} mm.",
                "train: the 10 underwater images every method calibrated on (each with the method's own poses). held-out: 5 "
                f"more underwater images of the same rig (capture `{label}-heldout`, seed {sc['spec'].seed + 1}), poses "
                "re-estimated with each calibrated camera fixed.",
                "Average Error = mean of |e_x| and |e_y|; RMSE = sqrt(mean ‖e‖²); Re-projection = mean ‖e‖; all in px over all "
                "corners, e = detected − predicted.",
                "Truth-based (what the paper could not measure): normal err = angle to the true port normal (deg); d0 err = "
                "estimated − true d0 (mm); fx err = estimated − true fx (px; pinhole methods absorb refraction into fx); "
                "pose t err = mean ‖t_est − t_true‖ over the train views (mm).",
                *([f"The board is bowed {sc['spec'].render.bow_mm:g} mm (tank): every method, and the truth, models it flat, so "
                   "'truth' train (true poses, flat board) shows the bow's own error; with the poses re-fit, and held out, the "
                   "truth is the floor again."] if sc["spec"].render.bow_mm else []),
                "Methods: zhang = OpenCV on the underwater corners; li_efl = in-air K and distortion with refraction at the "
                "optical centre, poses only (its default variant); liu_4d on all 10 (no 12/4 split here); truth = the true "
                "calibration (the floor set by corner detection).",
                f"sun_ga: strategy 3, median [min–max] over GA seeds {', '.join(map(str, SUN_GA_SEEDS))}; "
                + _sun_ga_settings_note(res["runs"]["sun_ga"]) + ".",
            ] + (["Paper column: Sun's Table 7 (real photos, 10 images, train)."] if paper else []),
        )
        report.write_text(ctx.out / name, text + report.markdown_table(res["table"], floatfmt=".4f"))
        df.to_csv(ctx.out / name.replace(".md", "_metrics.csv"), index=False)
        if paper:
            report.plot_corner_errors(res["runs"], load_observations(sc["obs"]), ctx.out / "sun_fig15_corner_errors.png", label)
        out[key] = res
    return out
