"""The result of a Monte Carlo run, [`MCResult`][hetero_h.montecarlo.MCResult], and the streaming
moments (host side, float64) it is computed from (`docs/design.md`, "Monte Carlo engine")."""

import dataclasses
import math
from collections.abc import Callable

import numpy as np


@dataclasses.dataclass(frozen=True)
class MCResult:
    """Result of [`run`][hetero_h.montecarlo.run]. Arrays are NumPy float64 over the flat output.

    - `mean` (d,), `cov` (d, d) unbiased (divisor `n − 1`; NaN when `n < 2`),
    - `n`: finite trials used in the moments, `n_failed`: non-finite trials (excluded),
      `trials`: trials done (`n + n_failed`), `failed`: their trial indices (sorted),
    - `mse` (d, d): `mean((y − r)(y − r)ᵀ)` about `reference` (None without one), `bias` `μ − r`,
    - `samples` (trials, d) in trial order, failed rows included as computed (after sign
      alignment), with `store_samples=True`; else None,
    - `m3` = `S3/n`, `m4` = `S4/n` (d, d): central moments `E[d_i² d_j]`, `E[d_i² d_j²]`,
    - `complete`: False when `max_chunks` stopped the run early; `seconds`: wall time of the
      call; `unravel`: maps a flat (d,) vector to the estimator's output structure.
    """

    mean: np.ndarray
    cov: np.ndarray
    n: int
    n_failed: int
    trials: int
    failed: np.ndarray
    m3: np.ndarray
    m4: np.ndarray
    reference: np.ndarray | None = None
    mse: np.ndarray | None = None
    samples: np.ndarray | None = None
    complete: bool = True
    seconds: float = float("nan")
    unravel: Callable | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def bias(self) -> np.ndarray | None:
        return None if self.reference is None else self.mean - self.reference

    @property
    def trace(self) -> float:
        """`tr(cov)`, the total variance (unbiased)."""
        return float(np.trace(self.cov))

    @property
    def mse_trace(self) -> float | None:
        """`E‖y − r‖²` (None without a reference)."""
        return None if self.mse is None else float(np.trace(self.mse))

    def _c(self):
        return self.cov * (self.n - 1) / self.n  # biased, M2 / n

    def _se(self, var: float) -> float:
        """`sqrt(var / n)`, NaN when no trial was valid (like `se_mean`, `se_cov`)."""
        if self.n == 0:
            return math.nan
        return math.sqrt(max(var, 0.0) / self.n)

    def se_mean(self) -> np.ndarray:
        """Standard error of each entry of `mean`: `sqrt(C_ii / n)` (NaN when `n < 2`)."""
        if self.n == 0:
            return np.full(self.mean.shape, np.nan)
        return np.sqrt(np.diag(self.cov) / self.n)

    def se_cov(self) -> np.ndarray:
        """Standard error (d, d) of each entry of `cov`: `sqrt((E[d_i² d_j²] − C_ij²) / n)`
        (NaN when `n < 2`)."""
        if self.n == 0:
            return np.full(self.cov.shape, np.nan)
        c = self._c()
        return np.sqrt(np.maximum(self.m4 - c**2, 0.0) / self.n)

    def se_trace(self) -> float:
        """Standard error of `trace`: `sqrt(Var(‖d‖²) / n)`, `Var(‖d‖²) = Σ_ij E[d_i²d_j²] − T²`."""
        if self.n == 0:
            return math.nan
        c = self._c()
        return self._se(float(self.m4.sum() - np.trace(c) ** 2))

    def se_mse_trace(self) -> float | None:
        """Standard error of `mse_trace`: `sqrt(Var(‖y − r‖²) / n)` (`docs/design.md`, "Monte Carlo
        engine")."""
        if self.reference is None:
            return None
        if self.n == 0:
            return math.nan
        c = self._c()
        b = self.bias
        return self._se(
            float(self.m4.sum() - np.trace(c) ** 2 + 4.0 * (self.m3 @ b).sum() + 4.0 * b @ c @ b)
        )

    def summary(self) -> str:
        """One line: trials, valid and failed counts, `tr(cov)` and `tr(MSE)` with their s.e."""
        s = (
            f"MCResult: {self.trials} trials, {self.n} valid, {self.n_failed} failed"
            f"{'' if self.complete else ' (stopped early)'}"
        )
        if self.n == 0:
            return s + "; 0 valid trials, no moments"
        s += f"; tr(cov) = {self.trace:.6g} ± {self.se_trace():.2g}"
        if self.mse is not None:
            s += f"; tr(MSE) = {self.mse_trace:.6g} ± {self.se_mse_trace():.2g}"
        return s

    def __repr__(self) -> str:
        fields = [f"n={self.n}", f"n_failed={self.n_failed}", f"trials={self.trials}",
                  f"d={self.mean.shape[0]}", f"trace={self.trace:.6g}",
                  f"se_trace={self.se_trace():.2g}"]
        if self.mse is not None:
            fields += [f"mse_trace={self.mse_trace:.6g}", f"se_mse_trace={self.se_mse_trace():.2g}"]
        if not self.complete:
            fields.append("complete=False")
        if self.samples is not None:
            fields.append(f"samples={self.samples.shape}")
        fields.append(f"seconds={self.seconds:.3g}")
        return f"MCResult({', '.join(fields)})"


@dataclasses.dataclass
class StreamingMoments:
    """Count `n`, mean (d,) and central sums `M2`, `S3`, `S4` (d, d) of a set of samples;
    `merge` combines two sets exactly (`docs/design.md`)."""

    n: int
    mean: np.ndarray
    M2: np.ndarray
    S3: np.ndarray
    S4: np.ndarray

    @classmethod
    def empty(cls, d):
        z = np.zeros((d, d))
        return cls(0, np.zeros(d), z, z.copy(), z.copy())

    def shifted(self, a):
        """The same sums about the centre `mean + a` (exact algebra; the first sums are 0)."""
        n, M2, S3, S4 = self.n, self.M2, self.S3, self.S4
        m = np.diag(M2)
        a2 = a * a
        M2n = M2 + n * np.outer(a, a)
        S3n = S3 - np.outer(m, a) - 2.0 * a[:, None] * M2 - n * np.outer(a2, a)
        S4n = (
            S4
            - 2.0 * a[None, :] * S3
            - 2.0 * a[:, None] * S3.T
            + np.outer(m, a2)
            + np.outer(a2, m)
            + 4.0 * np.outer(a, a) * M2
            + n * np.outer(a2, a2)
        )
        return M2n, S3n, S4n

    def merge(self, other: "StreamingMoments") -> "StreamingMoments":
        if other.n == 0:
            return self
        if self.n == 0:
            return other
        n = self.n + other.n
        mean = self.mean + (other.mean - self.mean) * (other.n / n)
        A = self.shifted(mean - self.mean)
        B = other.shifted(mean - other.mean)
        return StreamingMoments(n, mean, A[0] + B[0], A[1] + B[1], A[2] + B[2])
