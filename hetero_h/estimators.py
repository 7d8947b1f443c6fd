"""The one registry of estimators: every caller (`hh.fit(method=)`, `hetero_h.estimate`, the
CLI, the experiments) reads its method names here.

- [`SINGLE_PLANE`][]: the single-plane estimators of `hh.fit(method=)`, each an [`Estimator`][]:
  its name, the module that implements it, its public function, whether it takes the noise
  model (`sigma`, `sigmas`, `point_cov`) and its public noise-Jacobian function if it has one.
  The implementing module holds the `fit` entry of each of its estimators in a dict
  `FIT_METHODS` (name → `fn(x, xp, *, mask, ...) -> (H, Xi, info[, (frame, Hn, Xn)])`).
  Modules are imported on first use only (the optimal estimators need optimistix).
- [`JOINT_ROUTES`][]: the multi-plane routes of `hh.joint_homographies(method=)` with the least
  number of planes each needs.

Adding a single-plane estimator: write it and its `FIT_METHODS` entry in its module, add one
line to `SINGLE_PLANE` (and its public function to `hetero_h/__init__.py`).
"""

import importlib
from typing import NamedTuple

__all__ = ["Estimator", "JOINT_ROUTES", "SINGLE_PLANE", "get", "joint_routes", "min_planes", "names"]


class Estimator(NamedTuple):
    """One single-plane estimator of the registry."""

    name: str  #: the `method=` name of `hh.fit`
    module: str  #: the module of `hetero_h` implementing it (holding `FIT_METHODS[name]`)
    function: str  #: its public function, `hetero_h.<function>`
    noise_model: bool  #: whether it takes `sigma`, `sigmas`, `point_cov` (the optimal estimators)
    noise_jacobian: str | None = None  #: its public noise-Jacobian function, if any

    def fit_method(self):
        """The `hh.fit` entry: `fn(x, xp, *, mask, ...) -> (H, Xi, info[, (frame, Hn, Xn)])`."""
        return importlib.import_module(f"hetero_h.{self.module}").FIT_METHODS[self.name]

    def estimator(self):
        """The public estimator function (`hetero_h.dlt`, `hetero_h.gold_standard`, ...)."""
        return getattr(importlib.import_module("hetero_h"), self.function)


#: The single-plane estimators, in the order they are listed (the first is `fit`'s default).
SINGLE_PLANE = {
    e.name: e
    for e in (
        Estimator("normalized_dlt", "fit", "normalized_dlt", False, "normalized_dlt_noise_jacobian"),
        Estimator("dlt", "fit", "dlt", False, "dlt_noise_jacobian"),
        Estimator("gold_standard", "optimal", "gold_standard", True),
        Estimator("sampson", "optimal", "sampson_fit", True),
        Estimator("fns", "optimal", "fns", True),
        Estimator("hyper_renormalization", "optimal", "hyper_renormalization", True),
        Estimator("hyper_least_squares", "optimal", "hyper_least_squares", True),
    )
}

#: The joint (multi-plane) routes of `hh.joint_homographies` → the least number of planes each
#: needs (`hetero_h.joint.METHODS` equals it; a test holds them together).
JOINT_ROUTES = {"independent": 1, "svd": 4, "translation": 3, "wlra": 3, "weighted": 2, "ml": 2}


def names() -> tuple[str, ...]:
    """The single-plane method names, registry order."""
    return tuple(SINGLE_PLANE)


def joint_routes() -> tuple[str, ...]:
    """The joint route names, registry order."""
    return tuple(JOINT_ROUTES)


def min_planes(route: str) -> int:
    """The least number of planes the joint `route` needs."""
    return JOINT_ROUTES[route]


def get(name) -> Estimator:
    """The [`Estimator`][] called `name`; `ValueError` listing the names otherwise."""
    if not isinstance(name, str) or name not in SINGLE_PLANE:
        raise ValueError(f"method must be one of {sorted(SINGLE_PLANE)}, got {name!r}")
    return SINGLE_PLANE[name]
