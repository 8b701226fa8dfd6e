"""sun_ga: Sun's model against the truth optics, the GA, and the three strategies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.synth import observations, spec_with
from uwbench.methods import sun_ga, sun_ga_kernel, sun_model
from uwbench.scenes import optics


def test_euler_matrix_is_the_zyx_product():
    rng = np.random.default_rng(0)
    for psi, theta, phi in rng.uniform(-np.pi, np.pi, (20, 3)):
        R = sun_model.euler_zyx_matrix(psi, theta, phi)
        ref = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()
        assert np.abs(R - ref).max() < 1e-14
        np.testing.assert_allclose(sun_model.matrix_to_euler_zyx(R), Rotation.from_matrix(ref).as_euler("ZYX"), atol=1e-12)
    # The fitness's six entries (R's first two columns) are the matrix's, bit for bit, in float32 and float64.
    for dtype in (np.float32, np.float64):
        angles = rng.uniform(-np.pi, np.pi, (3, 50, 4)).astype(dtype)
        rows = sun_model.euler_zyx_rows(*angles)
        full = sun_model.euler_zyx_matrix(*angles)
        assert rows.dtype == full.dtype == dtype
        assert np.array_equal(rows, full[..., (0, 0, 1, 1, 2, 2), (0, 1, 0, 1, 0, 1)].transpose(2, 0, 1))


@pytest.mark.parametrize("h, t, n_g, n_w", [(20.0, 10.0, 1.49, 1.333), (5.0, 0.0, 1.5, 1.34), (60.0, 25.0, 1.8, 1.39)])
def test_sun_newton_projection_equals_the_truth_optics(h, t, n_g, n_w):
    K = optics.camera_matrix(1371.0, 1371.0, 959.5, 539.5)
    dist = np.array([-0.06, 0.02, 0.0005, -0.0003, 0.0])
    port = optics.FlatPort((0.0, 0.0, 1.0), h, t, 1.0, n_g, n_w)
    rng = np.random.default_rng(1)
    # Points over the whole image at 0.3-1.2 m: backproject a pixel grid and walk along the rays.
    u, v = np.meshgrid(np.linspace(0, 1919, 40), np.linspace(0, 1079, 25))
    o, d = optics.backproject(np.stack([u.ravel(), v.ravel()], 1), K, dist, port)
    X = o + d * rng.uniform(300, 1200, (len(d), 1))
    uv_true = optics.project(X, K, dist, port)
    uv_sun = sun_model.sun_project(X, h, t, n_g, n_w, K, dist)
    assert np.abs(uv_sun - uv_true).max() < 1e-9


def test_ga_finds_the_rastrigin_optimum_and_repeats_exactly():
    def rastrigin(p):
        return 10 * p.shape[1] + (p * p - 10 * np.cos(2 * np.pi * p)).sum(1)

    def run(seed):
        ga = sun_ga.GA([-5.12] * 3, [5.12] * 3, population=100, generations=500, rng=np.random.default_rng(seed),
                       operators="tuned", tournament_k=8, crossover_prob=0.9, blx_alpha=0.5, mutation_prob=0.2,
                       mutation_scale=0.1, mutation_scale_end=1e-4)
        return ga.run(rastrigin, np.random.default_rng(seed + 1).uniform(-5.12, 5.12, (100, 3)))

    best, f, hist = run(3)
    assert f < 1e-6 and np.abs(best).max() < 1e-4  # global minimum 0 at the origin, among ~10^3 local minima
    assert len(hist["best"]) == 500 and all(a >= b for a, b in zip(hist["best"], hist["best"][1:]))  # elitism
    best2, f2, hist2 = run(3)
    assert np.array_equal(best, best2) and f == f2 and hist == hist2


def _paper_ga(genes=10, seed=0, **kw):
    return sun_ga.GA([0.0] * genes, [4.0] * genes, population=kw.pop("population", 100), generations=kw.pop("generations", 1),
                     rng=np.random.default_rng(seed), operators="paper", tournament_k=2, crossover_prob=0.7,
                     mutation_prob=None, **kw)


def test_two_point_crossover_swaps_one_segment_between_paired_halves():
    ga = _paper_ga()
    parents = np.arange(99 * 10, dtype=float).reshape(99, 10)  # every gene value unique
    children = ga._two_point(parents)
    half = 49
    crossed = 0
    for i in range(half):
        a, b = parents[i], parents[i + half]
        from_b = children[i] == b
        assert np.all(from_b | (children[i] == a)) and np.array_equal(children[i + half], np.where(from_b, a, b))
        cols = np.flatnonzero(from_b)
        assert len(cols) == 0 or np.array_equal(cols, np.arange(cols[0], cols[-1] + 1))  # one contiguous segment
        crossed += len(cols) > 0
    assert np.array_equal(children[-1], parents[-1])  # the odd one out passes unchanged
    assert 0.4 * half < crossed <= 0.7 * half + 8  # XOVR 0.7, less the pairs whose two cuts coincide


def test_bga_mutation_steps_are_breeder_ga_steps():
    ga = _paper_ga(genes=10)
    x = np.full((20000, 10), 2.0)
    step = ga._bga_mutation(x) - x
    moved = step != 0
    m = sun_ga.BGA_GRADIENT
    assert abs(moved.mean() - 0.1 * (1 - (1 - 1 / m) ** m)) < 0.01  # Pm = 1 / genes, less the draws with delta = 0
    unit = 0.5 * sun_ga.BGA_SHRINK * 4.0 * 2.0 ** -(sun_ga.BGA_GRADIENT - 1)  # the finest step
    k = np.abs(step[moved]) / unit
    assert np.allclose(k, np.round(k), atol=1e-6) and k.max() < 2**sun_ga.BGA_GRADIENT
    # Small steps are the most frequent (the breeder GA's log-uniform-like step distribution).
    assert np.median(np.abs(step[moved])) < 0.1 * np.abs(step[moved]).max()
    assert abs((step[moved] > 0).mean() - 0.5) < 0.03


def test_the_operators_are_their_plain_formulas_bit_for_bit():
    """The paper operators' cheaper forms (argmin of two, copyto of the swapped genes, the bits' dot
    product) against the plain formulas on the same draws: the same individuals, bit for bit."""
    rng = np.random.default_rng(7)
    for trial in range(20):
        ga = _paper_ga(genes=10, seed=trial)
        pop = rng.uniform(0, 4, (100, 10))
        finite = np.round(rng.uniform(0, 3, 100), 1)  # many ties
        finite[rng.integers(0, 100, 10)] = np.inf
        plain = np.random.default_rng(trial)
        cand = plain.integers(0, 100, size=(99, 2))
        want = pop[cand[np.arange(99), np.argmin(finite[cand], axis=1)]]
        assert np.array_equal(ga._select(finite, pop, 99), want)
        cuts = np.sort(plain.integers(0, 11, size=(49, 2)), axis=1)
        col = np.arange(10)
        swap = (col >= cuts[:, :1]) & (col < cuts[:, 1:]) & (plain.random(49) < 0.7)[:, None]
        a, b = want[:49], want[49:98]
        crossed = want.copy()
        crossed[:49], crossed[49:98] = np.where(swap, b, a), np.where(swap, a, b)
        assert np.array_equal(ga._two_point(want), crossed)
        mask = plain.random(crossed.shape) < ga.pm
        sign = np.where(plain.random(crossed.shape) < 0.5, -1.0, 1.0)
        alpha = plain.random(crossed.shape + (sun_ga.BGA_GRADIENT,)) < 1.0 / sun_ga.BGA_GRADIENT
        delta = alpha @ (2.0 ** -np.arange(sun_ga.BGA_GRADIENT))
        mutated = crossed + mask * sign * delta * (0.5 * sun_ga.BGA_SHRINK * 4.0)
        assert np.array_equal(ga._bga_mutation(crossed), mutated)


def test_paper_operators_minimise_and_repeat_exactly():
    sphere = lambda p: ((p - 1.234) ** 2).sum(1)  # noqa: E731
    best, f, hist = _paper_ga(genes=4, generations=400).run(sphere, np.random.default_rng(9).uniform(0, 4, (100, 4)))
    assert f < 1e-6 and all(a >= b for a, b in zip(hist["best"], hist["best"][1:]))
    again = _paper_ga(genes=4, generations=400).run(sphere, np.random.default_rng(9).uniform(0, 4, (100, 4)))
    assert np.array_equal(best, again[0])


@pytest.fixture(scope="module")
def perpendicular():
    return observations(spec_with("sun2024"))


@pytest.fixture(scope="module")
def strategy3(perpendicular):
    return {p: sun_ga.calibrate(perpendicular[1], strategy=3, final_extrinsics=p) for p in ("none", "lsq")}


def test_strategy_3_paper_protocol_scores_each_image_with_its_own_ga_extrinsics(strategy3, record_property):
    c = strategy3["none"]
    assert c.converged, c.reason
    assert c.extra["protocol"].startswith("paper") and c.extra["ga"]["operators"] == "paper"
    per_image = c.extra["per_image_reprojection_px"]
    # What the tables read (extra) is what the harness scores with the calibration's own poses.
    assert len(per_image) == 10
    np.testing.assert_allclose(list(per_image.values()), c.residuals["per_view_px"]["water"], rtol=0, atol=1e-9)
    assert per_image == c.extra["per_image_reprojection_px_as_fit"]
    record_property("strategy3_paper_protocol_mean_px", c.residuals["reprojection_px"])
    hist = c.extra["fitness_history"]
    assert len(hist) == 10 and len(hist[0]["best"]) == 500 and len(hist[0]["mean"]) == 500
    # The last image is scored with its own refraction parameters: the others pay for carrying them.
    assert per_image[9] < np.median(list(per_image.values()))


def test_the_own_fit_reading_scores_each_image_at_the_end_of_its_own_run(strategy3, perpendicular):
    """Own-fit: image k with the extrinsics and refraction its own GA run ended with. The last image is the
    same under both readings (its refraction is the final one); the earlier ones fit at least as well as
    when they carry the last image's refraction, since each run kept its own best."""
    c = strategy3["none"]
    own, carried = c.extra["per_image_reprojection_px_own_fit"], c.extra["per_image_reprojection_px"]
    res = sun_ga.own_fit_residuals(c, perpendicular[1])
    assert sorted(res) == list(range(10))
    np.testing.assert_allclose([np.linalg.norm(res[k], axis=1).mean() for k in range(10)], [own[k] for k in range(10)],
                               rtol=0, atol=1e-9)
    # Each run's fitness (Eq. 23) is the mean squared error: its square root is the image's own-fit RMSE
    # (to 1e-3: the GA's fitness runs a fixed NEWTON_ITERS Newton steps, the residuals Newton to convergence).
    np.testing.assert_allclose([np.sqrt(np.mean(np.sum(res[k] ** 2, axis=1))) for k in range(10)],
                               c.extra["per_image_rms_at_own_fit_px"], rtol=1e-3)
    assert own[9] == pytest.approx(carried[9], abs=1e-12)
    assert np.mean(list(own.values())) < np.mean(list(carried.values()))


def test_strategy_1_has_one_reading():
    _, obs = observations(spec_with("sun2024", water=3, air=4))
    c = sun_ga.calibrate(obs, strategy=1, generations=5, population=8)
    if c.converged:
        assert c.extra["per_image_reprojection_px_own_fit"] == pytest.approx(c.extra["per_image_reprojection_px"], abs=1e-12)
    else:
        assert "does not image the board" in c.reason or "cannot map" in c.reason


def test_refit_is_ours_and_fits_better(strategy3, perpendicular, record_property):
    paper, refit = strategy3["none"], strategy3["lsq"]
    assert refit.extra["protocol"].startswith("refit (ours)")
    assert refit.extra["sun_parameters"] == paper.extra["sun_parameters"]  # same GA run, only the poses re-fitted
    # The tables' re-fit column re-fits a finished run's poses instead of running its GA again: the same numbers,
    # and from the run as read back from its calibration.json.
    assert sun_ga.refit_per_image(paper, perpendicular[1]) == refit.extra["per_image_reprojection_px"]
    from uwbench.methods.calibration import Calibration

    assert sun_ga.refit_per_image(Calibration.from_dict(paper.to_dict()), perpendicular[1]) == refit.extra["per_image_reprojection_px"]
    record_property("strategy3_refit_mean_px", refit.residuals["reprojection_px"])
    assert refit.residuals["reprojection_px"] < 0.3 < paper.residuals["reprojection_px"]
    assert sun_ga.calibrate(perpendicular[1], strategy=3, seed=5).extra["sun_parameters"] != paper.extra["sun_parameters"]


@pytest.mark.slow  # full GA runs at the paper's settings (~20 s): CI runs it in the slow pass
def test_strategies_1_and_2_do_worse_and_their_bounds_hold_the_boards(perpendicular, strategy3, record_property, capsys):
    truth, obs = perpendicular
    s3 = strategy3["none"].residuals["reprojection_px"]
    c2 = sun_ga.calibrate(obs, strategy=2)
    c1 = sun_ga.calibrate(obs, strategy=1, generations=500)
    s1, s2 = c1.residuals["reprojection_px"], c2.residuals["reprojection_px"]
    record_property("strategy1_500gen_mean_reprojection_px", s1)
    record_property("strategy2_mean_reprojection_px", s2)
    with capsys.disabled():
        print(f"\nsun_ga noise-free sun2024, paper protocol and operators: strategy 1 (500 gen) {s1:.3f} px, "
              f"strategy 2 {s2:.3f} px, strategy 3 {s3:.3f} px")
    # The paper's point (Tables 3, 4, 6): without zhang's extrinsics the GA does not find the poses.
    # Strategy 1 with the paper's operators may end on an individual that cannot image every corner: a failure.
    assert (not c1.converged or s1 > 3 * s3) and s2 > 3 * s3
    true_tz = max(abs(v["camera_from_board"]["cam0"]["t"][2]) for v in truth["sets"]["water"])
    limit = c2.extra["translation_bounds_mm"]["limit"]
    assert true_tz > 500 and limit > true_tz  # the paper's +-500 mm could not hold the farthest board
    assert sun_ga.translation_limit(obs, "cam0", {"translation_limit_mm": 500.0}, {})[0] == 500.0  # the paper's, if asked


def test_the_tables_show_the_per_image_errors_of_extra():
    from uwbench.bench.harness.experiments import sun_ga_jobs, sun_per_image_table

    truth, obs = observations(spec_with("sun2024", water=3, air=4))
    seeds = (0, 1, 2)
    jobs = sun_ga_jobs(obs, seeds=seeds)
    runs = {key: sun_ga.calibrate(o, **{**opts, "generations": 10, "population": 12}) for key, (_, o, opts) in jobs.items()}
    refit = {s: sun_ga.refit_per_image(runs[(3, s)], obs) for s in seeds}
    df = sun_per_image_table(runs, truth, seeds=seeds, refit=refit)
    from uwbench.bench.harness.report import fmt_spread

    ok = [s for s in seeds if refit[s]]
    vals = [refit[s][0] for s in ok]
    assert df.loc[0, "S3 re-fit (ours)"].startswith(fmt_spread(vals))
    columns = {(1, "per_image_reprojection_px"): "S1 ours"}
    for k in (2, 3):
        columns[(k, "per_image_reprojection_px")] = f"S{k} ours (carried)"
        columns[(k, "per_image_reprojection_px_own_fit")] = f"S{k} ours (own-fit)"
    for (k, key), col in columns.items():
        # A run that did not converge (its best individual cannot image a corner) is left out of the spread.
        ok = [s for s in seeds if runs[(k, s)].converged]
        assert ok
        for i in range(3):
            vals = [runs[(k, s)].extra[key][i] for s in seeds]
            assert df.loc[i, col] == fmt_spread([v if runs[(k, s)].converged else None for v, s in zip(vals, seeds)])
            assert df.loc[i, col].endswith("]" if len(ok) == len(seeds) else f"({len(ok)}/{len(seeds)} seeds)")
        means = [np.mean(list(runs[(k, s)].extra[key].values())) for s in ok]
        assert df.loc[3, col].startswith(fmt_spread(means).split(" ")[0] + " [")
    tz = [runs[(1, s)].extra["per_image_tz_mm"][0] for s in seeds if runs[(1, s)].converged]
    assert df.loc[0, "S1 GA t_z (mm)"].startswith(fmt_spread(tz).split(" (")[0])
    assert df.loc[0, "t_z true (mm)"] == truth["sets"]["water"][0]["camera_from_board"]["cam0"]["t"][2]


@pytest.mark.slow  # full GA runs at the paper's settings (~20 s): CI runs it in the slow pass
def test_tilted_port_runs_and_reports_its_worse_result(record_property):
    truth, obs = observations(spec_with("sun2024-tilted"))
    c = sun_ga.calibrate(obs)
    assert c.converged and c.cameras[0].port.normal == (0.0, 0.0, 1.0)  # misspecified by design: no tilt
    record_property("tilted3deg_strategy3_mean_reprojection_px", c.residuals["reprojection_px"])
    assert np.isfinite(c.residuals["reprojection_px"])


def test_bad_options_are_errors_and_bad_data_are_reasons():
    from uwbench.methods.errors import OptionError

    _, obs = observations(spec_with("sun2024", water=2, air=4))
    with pytest.raises(OptionError, match="strategy: 4 is not one of 1, 2, 3"):
        sun_ga.calibrate(obs, strategy=4)
    with pytest.raises(OptionError, match="n_glass_range"):
        sun_ga.calibrate(obs, n_glass_range="1.5")
    with pytest.raises(OptionError, match=r"crossover_prob: must be in \[0, 1\], or -1"):
        sun_ga.calibrate(obs, crossover_prob=-0.5)
    with pytest.raises(OptionError, match="operators: 'geatpy' is not one of paper, tuned"):
        sun_ga.calibrate(obs, operators="geatpy")
    with pytest.raises(OptionError, match=r"tournament_k: 8 is larger than the population \(7\)"):
        sun_ga.calibrate(obs, operators="tuned", population=7)
    _, stereo = observations(spec_with("liu2022-sim", water=2, air=3))
    assert "one camera" in sun_ga.calibrate(stereo).reason


needs_kernel = pytest.mark.skipif(sun_ga_kernel.backend() != "drjit" and not sun_ga_kernel._llvm_ready(),
                                  reason="drjit's LLVM backend is not available")


def _fitness_case(n_views: int, seed: int):
    """A camera, n_views boards and their noisy Sun-model pixels; gene bounds as sun_ga's strategy 1."""
    rng = np.random.default_rng(seed)
    K = optics.camera_matrix(1371.0, 1371.0, 959.5, 539.5)
    dist = np.array([-0.06, 0.02, 0.0005, -0.0003, 0.01])
    gx, gy = np.meshgrid(np.arange(9) * 30.0 - 120, np.arange(6) * 30.0 - 75)
    pts = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    refraction = np.array([20.0, 8.0, 1.49, 1.333])
    exts, uvs = [], []
    for _ in range(n_views):
        ext = np.r_[rng.normal(0, 0.3, 3), rng.normal(0, 80, 2), rng.uniform(400, 1500)]
        X = pts @ sun_model.euler_zyx_matrix(*ext[:3]).T + ext[3:]
        exts.append(ext)
        uvs.append(sun_model.sun_project(X, *refraction, K, dist) + rng.normal(0, 0.2, (len(pts), 2)))
    lo = np.r_[np.tile([-np.pi] * 3 + [-1500.0] * 3, n_views), 1.0, 0.0, 1.4, 1.3]
    hi = np.r_[np.tile([np.pi] * 3 + [1500.0] * 3, n_views), 100.0, 30.0, 1.9, 1.4]
    return pts, uvs, K, dist, np.r_[np.concatenate(exts), refraction], lo, hi, rng


@needs_kernel
@pytest.mark.parametrize("n_views", [1, 4])
def test_the_drjit_fitness_is_the_numpy_fitness_bit_for_bit(n_views):
    pts, uvs, K, dist, truth, lo, hi, rng = _fitness_case(n_views, seed=n_views)
    ref = sun_ga._fitness_fn([pts] * n_views, uvs, K, dist, n_views, backend="numpy")
    jit = sun_ga._fitness_fn([pts] * n_views, uvs, K, dist, n_views, backend="drjit")
    populations = {
        "near the truth": truth + rng.normal(0, 1e-3, (100, len(truth))) * (hi - lo),
        "uniform in the bounds (most corners infeasible)": rng.uniform(lo, hi, (100, len(lo))),
        "boards inside the housing": np.r_[truth[:-4], truth[-4:]] + np.zeros((37, 1)),
    }
    populations["boards inside the housing"][:, 5::6] = rng.uniform(-50, 25, (37, n_views))  # t_z <= t + h
    # An individual whose corner lies on the optical axis (r_w = 0), and one with a board straddling the glass.
    axis = truth.copy()
    axis[:6] = [0.0, 0.0, 0.0, 120.0, 75.0, 800.0]
    straddle = truth.copy()
    straddle[:6] = [0.0, 1.4, 0.0, 0.0, 0.0, 60.0]
    populations["on the axis and straddling"] = np.stack([axis, straddle, truth])
    for name, pop in populations.items():
        pop = np.clip(pop, lo, hi)
        a, b = ref(pop), jit(pop)
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape == (len(pop),), name
        assert np.array_equal(a, b, equal_nan=True), f"{name}: {np.flatnonzero(a != b)[:10]} differ"
        if name != "near the truth":  # the penalty branch ran: one penalised corner adds 1e8 / corners to the mean
            assert np.any(a >= sun_ga._INVALID_PX2 / (n_views * len(pts))), name
    # Newton to its step limit: a tolerance no float32 root meets leaves every corner pending for 30 steps.
    for backend in ("numpy", "drjit"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(sun_ga, "FITNESS_TOL_MM", -1.0)
            f = sun_ga._fitness_fn([pts] * n_views, uvs, K, dist, n_views, backend=backend)(np.clip(truth[None], lo, hi))
        if backend == "numpy":
            limit = f
    assert np.array_equal(limit, f, equal_nan=True) and np.all(limit >= sun_ga._INVALID_PX2)


@needs_kernel
def test_a_ga_run_is_the_same_with_either_fitness(monkeypatch):
    _, obs = observations(spec_with("sun2024", water=3, air=4), noise_px=0.2)
    runs = {}
    for backend in ("numpy", "drjit"):
        monkeypatch.setenv("UWBENCH_SUN_FITNESS", backend)
        runs[backend] = sun_ga.calibrate(obs, strategy=3, generations=60, population=40, seed=2)
        assert runs[backend].extra["fitness_backend"] == backend
    a, b = runs["numpy"].extra, runs["drjit"].extra
    assert a["fitness_history"] == b["fitness_history"] and a["sun_parameters"] == b["sun_parameters"]
    assert a["per_image_reprojection_px"] == b["per_image_reprojection_px"]


def test_the_fitness_backend_is_chosen_by_the_environment(monkeypatch):
    monkeypatch.setenv("UWBENCH_SUN_FITNESS", "numpy")
    assert sun_ga_kernel.backend() == "numpy"
    monkeypatch.setenv("UWBENCH_SUN_FITNESS", "fortran")
    with pytest.raises(ValueError, match="UWBENCH_SUN_FITNESS='fortran'"):
        sun_ga_kernel.backend()
    monkeypatch.delenv("UWBENCH_SUN_FITNESS")
    assert sun_ga_kernel.backend() == ("drjit" if sun_ga_kernel._llvm_ready() else "numpy")


@needs_kernel
def test_the_kernels_run_on_one_drjit_thread_only_where_no_other_thread_can_render(monkeypatch):
    import threading

    import drjit as dr

    monkeypatch.delenv("UWBENCH_SUN_FITNESS", raising=False)
    class Named:
        def __init__(self, name):
            self.name = name

    before = dr.thread_count()
    me = threading.current_thread()
    for others, alone in (([], True), ([Named("tqdm_monitor")], True),  # tqdm's monitor never launches kernels
                          ([Named("tqdm_monitor"), Named("Dask-Offload_0")], True),  # nor Dask's offload thread
                          ([Named("uwbench-paper-background")], False)):  # another thread (paper's background renders)
        monkeypatch.setattr(threading, "enumerate", lambda others=others: [me, *others])
        with sun_ga_kernel.one_thread():
            assert dr.thread_count() == (1 if alone else before), [t.name for t in others]
        assert dr.thread_count() == before


def _kernel_threads_in_a_job(_):
    import drjit as dr

    with sun_ga_kernel.one_thread():
        return dr.thread_count()


@needs_kernel
def test_an_in_process_run_after_a_local_cluster_closed_runs_the_kernels_on_one_thread(monkeypatch):
    # A cluster leaves Dask's offload thread behind in the client: `uwbench bench sweep`'s 1-worker
    # baselines after its first 2-worker run kept drjit's whole pool (1.7x the CPU, part of it on the
    # core a single worker should leave idle), so the benchmark's baseline was no single worker.
    import drjit as dr

    from uwbench.bench.runtime.executor import JobPool, map_jobs

    monkeypatch.delenv("UWBENCH_SUN_FITNESS", raising=False)
    if dr.thread_count() < 2:
        pytest.skip("drjit's pool has one thread on this machine: nothing to pin")
    with JobPool(workers=2) as pool:
        on_workers = map_jobs(_kernel_threads_in_a_job, [(0,), (1,)], pool=pool, progress=False)
    assert on_workers == [1, 1]
    assert map_jobs(_kernel_threads_in_a_job, [(0,)], workers=1, progress=False) == [1]
    assert dr.thread_count() >= 2  # restored after the job


def _without_timing(c) -> dict:
    d = c.to_dict()
    d.pop("runtime_s")
    d["extra"].pop("lockstep", None)
    return d


@needs_kernel
def test_scoring_populations_together_gives_each_its_own_fitness_bit_for_bit():
    # Problems with different corners and intrinsics (the per-lane intrinsics), populations near their
    # truth (Newton settles in a few steps) and uniform in the bounds (some populations need more steps
    # than the rest: their lanes go on alone), and one that runs Newton to its step limit.
    cases = [_fitness_case(1, seed=11), _fitness_case(1, seed=12), _fitness_case(3, seed=13)]
    K2 = cases[1][2].copy()
    K2[0, 0] *= 1.01
    cases[1] = (cases[1][0], cases[1][1], K2, *cases[1][3:])
    requests = []
    for pts, uvs, K, dist, truth, lo, hi, rng in cases:
        n = len(uvs)
        f = sun_ga._fitness_fn([pts] * n, uvs, K, dist, n, backend="drjit")
        requests.append((f, np.clip(truth + rng.normal(0, 1e-3, (60, len(truth))) * (hi - lo), lo, hi)))
        requests.append((f, rng.uniform(lo, hi, (40, len(lo)))))
    alone = [f(pop) for f, pop in requests]
    for order in (range(len(requests)), [5, 0, 3, 1, 4, 2], [1, 3]):
        together = sun_ga.score_requests([requests[i] for i in order])
        for i, got in zip(order, together):
            assert np.array_equal(got, alone[i], equal_nan=True), f"request {i} in batch {list(order)}"
    with pytest.MonkeyPatch.context() as mp:  # a tolerance no float32 root meets: 30 steps for every corner
        mp.setattr(sun_ga, "FITNESS_TOL_MM", -1.0)
        pts, uvs, K, dist, truth, lo, hi, _ = cases[0]
        stuck = sun_ga._fitness_fn([pts], uvs, K, dist, 1, backend="drjit")
    stuck_alone = stuck(requests[0][1])
    with pytest.raises(ValueError, match="share their constants"):
        sun_ga.score_requests([requests[0], (stuck, requests[0][1])])
    assert np.all(stuck_alone >= sun_ga._INVALID_PX2)


@needs_kernel
def test_lockstep_calibrations_are_the_separate_calibrations():
    obs = observations(spec_with("sun2024"))[1]
    other = observations(spec_with("sun2024", seed=77), noise_px=0.3, seed=5)[1]  # another zhang K: per-lane intrinsics
    jobs = [(obs, {"strategy": 1, "seed": 0, "generations": 60}), (obs, {"strategy": 2, "seed": 1, "generations": 25}),
            (obs, {"strategy": 3, "seed": 0, "generations": 30}), (other, {"strategy": 3, "seed": 2, "generations": 30}),
            (obs, {"strategy": 3, "seed": 3, "generations": 20, "final_extrinsics": "ga", "final_generations": 10}),
            (other, {"strategy": 2, "seed": 4, "generations": 20, "operators": "tuned", "final_extrinsics": "lsq"}),
            (obs, {"strategy": 3, "seed": 0, "generations": 30, "held_out": "last:2"})]
    alone = [sun_ga.calibrate(o, **opts) for o, opts in jobs]
    together = sun_ga.calibrate.lockstep(jobs)
    for i, (a, b) in enumerate(zip(alone, together)):
        assert _without_timing(a) == _without_timing(b), f"job {i}: {jobs[i][1]}"
        assert b.extra["lockstep"]["runs"] == len(jobs) and "lockstep" not in a.extra
        assert 0 < b.runtime_s < sum(c.runtime_s for c in together)
    # A run that raises (a bad option) raises for all, or with errors="return" is its exception alone.
    from uwbench.methods.errors import OptionError

    with pytest.raises(OptionError, match="population"):
        sun_ga.calibrate.lockstep([jobs[2], (obs, {"population": 2})])
    kept = sun_ga.calibrate.lockstep([jobs[2], (obs, {"population": 2})], errors="return")
    assert _without_timing(kept[0]) == _without_timing(alone[2]) and isinstance(kept[1], OptionError)
    # A run that fails on its data fails alone; the others go on.
    bad = load_like_without_air(obs)
    mixed = sun_ga.calibrate.lockstep([jobs[2], (bad, {"strategy": 3, "generations": 5})])
    assert _without_timing(mixed[0]) == _without_timing(alone[2])
    assert not mixed[1].converged and "air" in mixed[1].reason


def load_like_without_air(obs):
    """The observations with no in-air views: sun_ga's zhang step cannot run."""
    import copy

    from uwbench.methods.observations import load_observations

    d = copy.deepcopy(obs if isinstance(obs, dict) else obs.to_dict())
    d["sets"]["air"] = []
    return load_observations(d)


def test_request_count_is_the_populations_a_calibration_yields(monkeypatch):
    from uwbench.methods.entry import resolve_options
    from uwbench.methods.observations import load_observations

    # Tiny GAs fit badly; scoring their result (which may not project) is not what is counted here.
    monkeypatch.setattr(sun_ga, "per_image_errors", lambda *a: {})
    obs = load_observations(observations(spec_with("sun2024"))[1])
    for given in ({"strategy": 1, "generations": 4}, {"strategy": 2, "generations": 3},
                  {"strategy": 3, "generations": 2, "final_extrinsics": "ga", "final_generations": 3},
                  {"strategy": 3, "generations": 2, "final_extrinsics": "lsq"}, {"strategy": 3, "generations": 0}):
        o = resolve_options(sun_ga.NAME, sun_ga.OPTIONS, {**given, "population": 8})
        o.pop("held_out")
        if o["generations"] == 0:  # the paper's 500 per image: count without running it
            images = len(obs.require_views("water", obs.camera_names[0], 1, sun_ga.NAME))
            assert sun_ga.request_count(obs, o) == images * 501
            continue
        steps, n = sun_ga._calibrate(obs, o), 0
        try:
            request = next(steps)
            while True:
                n += 1
                request = steps.send(sun_ga.score_requests([request])[0])
        except StopIteration:
            pass
        assert n == sun_ga.request_count(obs, o), given


def test_a_lockstep_reports_its_progress_up_to_one(monkeypatch):
    from uwbench.methods import entry

    monkeypatch.setattr(entry, "PROGRESS_INTERVAL_S", 0.0)  # every round, to see them all
    obs = observations(spec_with("sun2024"))[1]
    seen = []
    jobs = [(obs, {"strategy": 3, "generations": 4, "population": 8}), (obs, {"strategy": 1, "generations": 30, "population": 8}),
            (obs, {"population": 2})]  # a bad option: its run ends at once, counted as done
    out = sun_ga.calibrate.lockstep(jobs, errors="return", progress=seen.append)
    assert isinstance(out[2], Exception)
    assert seen == sorted(seen) and seen[-1] == 1.0 and 0 < seen[0] < 0.2
    # Strategy 3 on 10 images is 50 populations, strategy 1 31: the rounds after the first run ends
    # move by the second's alone.
    assert len(seen) >= 50
