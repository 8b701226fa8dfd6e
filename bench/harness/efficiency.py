"""A method's errors over noise seeds against the Cramér-Rao bound (efficiency), and its reported
uncertainty against its real errors (coverage).

- ``efficiency(errors, crlb_sigma)``: RMSE over the seeds / the bound's sigma (>= 1 for an unbiased
  estimator, up to Monte Carlo noise; 1 is efficient), with the bias (mean error / sigma) and the
  spread (SD / sigma) beside it, since RMSE^2 = bias^2 + SD^2. For an unsigned error (the normal's
  angle from the truth) pass ``signed=False``: only the RMS ratio is meaningful, against the bound's
  RMS (crlb's ``normal_angle_deg``).
- ``coverage(errors, reported_sigmas)``: the fraction of seeds whose |error| is within 1 and 2 of
  the method's own reported sigma (68.27 % and 95.45 % for an honest Gaussian sigma) and the mean
  normalised squared error NEES = mean((error / sigma)^2) (1 when honest); ``verdict`` is
  ``coverage_verdict``'s. A method that reports no sigma gets ``"not reported"``.
- ``coverage_verdict``: "over-confident" when either fraction is below its binomial band (the
  nominal fraction minus ``z`` binomial standard deviations for that many seeds), "under-confident"
  when the 1-sigma fraction is above its band, else "consistent".
"""

from __future__ import annotations

import math

import numpy as np

NOMINAL_1SIGMA = math.erf(1 / math.sqrt(2))  # 0.6827
NOMINAL_2SIGMA = math.erf(2 / math.sqrt(2))  # 0.9545
VERDICT_Z = 3.0
NOT_REPORTED = "not reported"


def _finite(values) -> np.ndarray:
    a = np.asarray(values, dtype=float).ravel()
    return a[np.isfinite(a)]


def efficiency(errors, crlb_sigma: float, *, signed: bool = True) -> dict:
    """RMSE / CRLB sigma over the seeds' errors (estimate - truth), with the bias and spread in sigmas."""
    e = _finite(errors)
    if not (crlb_sigma is not None and math.isfinite(crlb_sigma) and crlb_sigma > 0):
        raise ValueError(f"efficiency needs a positive finite CRLB sigma (got {crlb_sigma})")
    if len(e) < 2:
        raise ValueError(f"efficiency needs at least 2 finite errors (got {len(e)})")
    rmse = float(np.sqrt(np.mean(e**2)))
    out = {"n": len(e), "rmse": rmse, "crlb_sigma": float(crlb_sigma), "efficiency": rmse / crlb_sigma}
    if signed:
        out |= {"bias": float(e.mean()), "bias_over_crlb": float(e.mean()) / crlb_sigma,
                "sd_over_crlb": float(e.std(ddof=1)) / crlb_sigma}
    return out


def binomial_band(p: float, n: int, z: float = VERDICT_Z) -> tuple[float, float]:
    """p -/+ z binomial standard deviations of a fraction over n trials, clipped to [0, 1]."""
    half = z * math.sqrt(p * (1 - p) / n)
    return max(0.0, p - half), min(1.0, p + half)


def coverage(errors, reported_sigmas) -> dict:
    """How often the errors fall within 1 and 2 reported sigmas, and the NEES; seeds without a sigma are left out."""
    if reported_sigmas is None:
        return {"n": 0, "verdict": NOT_REPORTED}
    e = np.asarray(errors, dtype=float).ravel()
    s = np.asarray([np.nan if v is None else v for v in np.ravel(np.asarray(reported_sigmas, dtype=object))], dtype=float)
    if s.shape != e.shape:
        raise ValueError(f"coverage needs one reported sigma per error ({len(s)} sigmas for {len(e)} errors)")
    ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
    if not ok.any():
        return {"n": 0, "verdict": NOT_REPORTED}
    z = e[ok] / s[ok]
    out = {"n": int(ok.sum()), "within_1sigma": float(np.mean(np.abs(z) <= 1)), "within_2sigma": float(np.mean(np.abs(z) <= 2)),
           "nees": float(np.mean(z**2))}
    return out | {"verdict": coverage_verdict(out)}


def coverage_verdict(cov: dict, z: float = VERDICT_Z) -> str:
    """'over-confident', 'under-confident', 'consistent' or 'not reported' for a ``coverage`` result."""
    n = cov.get("n", 0)
    if not n:
        return NOT_REPORTED
    lo1, hi1 = binomial_band(NOMINAL_1SIGMA, n, z)
    lo2, _ = binomial_band(NOMINAL_2SIGMA, n, z)
    if cov["within_1sigma"] < lo1 or cov["within_2sigma"] < lo2:
        return "over-confident"
    if cov["within_1sigma"] > hi1:
        return "under-confident"
    return "consistent"
