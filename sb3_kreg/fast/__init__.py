"""The kernels of the fast training steps: a library that knows no algorithm (it imports only torch, NumPy, SB3).

- :mod:`sb3_kreg.fast.kernels`: forward and backward passes of SB3's plain MLPs written out;
- :mod:`sb3_kreg.fast.adam`: Adam's fused kernel, chosen in place and called directly;
- :mod:`sb3_kreg.fast.ops`: the small operations (Polyak update, replay sampling, mode check, denormals) and
  the probe of the private torch ops the step uses.

The algorithm-aware step that uses them is :class:`~sb3_kreg.common.fast_step.FastStep`.
"""

from sb3_kreg.fast.adam import FusedAdamStepper, fused_adam_works, set_adam_kernel_
from sb3_kreg.fast.kernels import MLPKernel, MLPNetworks
from sb3_kreg.fast.ops import (
    MODE_FREE_MODULES,
    clear_grads,
    flush_denormals,
    is_mode_free,
    private_ops_work,
    sample_plain_replay,
    soft_update_,
)

__all__ = [
    "MODE_FREE_MODULES",
    "FusedAdamStepper",
    "MLPKernel",
    "MLPNetworks",
    "clear_grads",
    "flush_denormals",
    "fused_adam_works",
    "is_mode_free",
    "private_ops_work",
    "sample_plain_replay",
    "set_adam_kernel_",
    "soft_update_",
]
