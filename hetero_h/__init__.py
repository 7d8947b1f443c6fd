"""hetero_h: homography estimation under heteroscedastic noise, in JAX.

The science is Chen & Suter, "Homography estimation and heteroscedastic noise — a first order
perturbation analysis" (Monash MECSE-32-2005); equation numbers in docstrings are the report's.
float64 is the caller's choice: this package never changes JAX's global configuration.
"""

from . import datasets as datasets
from . import estimators as estimators
from . import montecarlo as montecarlo
from . import normalization as normalization
from . import scaleout as scaleout
from . import status as status
from . import synthetic as synthetic
from ._jaxcompat import start_cpu_backend_single_threaded as start_cpu_backend_single_threaded
from .compile_cache import enable_compilation_cache as enable_compilation_cache
from .covariance import RadialCorrection as RadialCorrection
from .covariance import autodiff_noise_jacobian as autodiff_noise_jacobian
from .covariance import dlt_noise_jacobian as dlt_noise_jacobian
from .covariance import homography_covariance as homography_covariance
from .covariance import normalized_dlt_noise_jacobian as normalized_dlt_noise_jacobian
from .covariance import radial_correction as radial_correction
from .covariance import transfer_covariance as transfer_covariance
from .covariance import transfer_jacobians as transfer_jacobians
from .dlt import DLTInfo as DLTInfo
from .dlt import design_matrix as design_matrix
from .dlt import dlt as dlt
from .dlt import normalized_dlt as normalized_dlt
from .fit import Fit as Fit
from .fit import fit as fit
from .geometry import sampson_error as sampson_error
from .geometry import symmetric_transfer_error as symmetric_transfer_error
from .geometry import transfer as transfer
from .geometry import transfer_error as transfer_error
from .kcr import JointBound as JointBound
from .kcr import kcr_bound as kcr_bound
from .kcr import kcr_bound_joint as kcr_bound_joint
from .noise_level import NoiseLevel as NoiseLevel
from .noise_level import estimate_noise_level as estimate_noise_level
from .normalization import normalization_inverse as normalization_inverse
from .normalization import normalization_transform as normalization_transform
from .normalization import representative as representative
from .parameterization import from_h33 as from_h33
from .parameterization import to_h33 as to_h33
from .status import Status as Status

__version__ = "0.1.0"
from . import io as io
from . import robust as robust
from .io import read_matches as read_matches
from .robust import RobustInfo as RobustInfo
from .robust import robust_homography as robust_homography

#: imported on first use: the application modules (`hh.estimate`, `hh.plot`: matplotlib), the
#: modules built on optimistix (the optimal, joint and rank-4 estimators, and the plane
#: detection, which refines with the joint fit) and the accuracy measures (`hh.metrics`:
#: scipy), so that `import hetero_h` for a DLT or a `fit` does not load them
_LAZY_MODULES = ("estimate", "plot", "optimal", "joint", "rank4", "wlra", "planes", "metrics", "pose")
_LAZY_NAMES = {
    "OptimalInfo": "optimal", "JointInfo": "joint", "constrained_dlt": "joint", "joint_homographies": "joint",
    "detect_planes": "planes", "decompose_homography": "pose", "PoseInfo": "pose",
    "joint_pose": "pose", "JointPoseInfo": "pose",
    "match_planes": "metrics", "misclassification_error": "metrics", "transfer_mse": "metrics",
    # the registered estimators of the lazy modules (hetero_h.estimators)
    **{e.function: e.module for e in estimators.SINGLE_PLANE.values() if e.module in _LAZY_MODULES},
}


def __getattr__(name):
    import importlib

    if name in _LAZY_MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY_NAMES:
        return getattr(importlib.import_module(f".{_LAZY_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_MODULES) | set(_LAZY_NAMES))
