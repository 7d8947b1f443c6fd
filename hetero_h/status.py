"""The per-instance status codes of every estimator, and what each one means (one table).

A status is carried through `jit` and `vmap` as an int32 (`info.status`); compare it with the
members of [`Status`][]. [`MEANING`][] is the one statement of what each code means for a
single-plane estimator (`dlt`, `normalized_dlt`, `fit`, the optimal estimators); the README's
status table repeats it with what the multi-plane and robust estimators add.

**Raising** (`throw=` of the single-plane estimators, `robust_homography` and `joint_homographies`): with the default `throw=None` an eager
call raises for `NONFINITE_INPUT` and `DEGENERATE` (`ValueError` naming the cause) and warns
(`RuntimeWarning`) for `MAX_STEPS` and `NONFINITE_RESULT`; a traced call never raises.
`throw=True` raises for every status but `OK`, eagerly (the same messages) and under
`jit`/`vmap` (`equinox.error_if`); `throw=False` never raises for a value: the estimate is NaN
and the status says why, eagerly too.
"""

import enum

__all__ = ["MEANING", "Status"]


class Status(enum.IntEnum):
    """Per-instance status codes carried through `jit` (`info.status`); [`MEANING`][] says what
    each means."""

    OK = 0
    NONFINITE_INPUT = 1
    DEGENERATE = 2
    MAX_STEPS = 3
    NONFINITE_RESULT = 4
    #: a robust estimator found no model supported by enough points (e.g. all outliers)
    NO_CONSENSUS = 5

    def __str__(self) -> str:
        return self.name


#: What each status means (the estimate returned with it is NaN unless the status is `OK`).
MEANING = {
    Status.OK: "a valid estimate (an iterative solver converged)",
    Status.NONFINITE_INPUT: "a kept point (or noise block) is NaN or Inf",
    Status.DEGENERATE: "the homography is not determined by the kept points: fewer than 4 "
    "(fit: 5, or 5 distinct matches), collinear or coincident points in a view, or a null "
    "direction not resolved",
    Status.MAX_STEPS: "an iterative solver hit its bound max_steps before converging",
    Status.NONFINITE_RESULT: "an iterate became NaN or Inf",
    Status.NO_CONSENSUS: "a robust estimator found no model supported by enough points",
}
