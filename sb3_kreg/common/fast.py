"""Moved to :mod:`sb3_kreg.fast` (this module re-exports its pieces for code that imports them from here)."""

from sb3_kreg.fast.adam import FusedAdamStepper, set_adam_kernel_
from sb3_kreg.fast.kernels import MLPKernel
from sb3_kreg.fast.ops import (
    MODE_FREE_MODULES,
    flush_denormals,
    is_mode_free,
    sample_plain_replay,
    soft_update_,
)

__all__ = [
    "MODE_FREE_MODULES",
    "FusedAdamStepper",
    "MLPKernel",
    "flush_denormals",
    "is_mode_free",
    "sample_plain_replay",
    "set_adam_kernel_",
    "soft_update_",
]
