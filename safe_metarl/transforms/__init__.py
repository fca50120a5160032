"""TorchRL transforms: the ICCBF-QP safety filter and its action codec.

Examples:
    >>> from torchrl.envs import TransformedEnv
    >>> from safe_metarl.envs import CruiseEnv
    >>> from safe_metarl.transforms import SafetyFilter
    >>> base = CruiseEnv(num_envs=2, seed=0)
    >>> env = TransformedEnv(base, SafetyFilter(base.system, orders=2, qp="batched"))
"""

from safe_metarl.transforms.safety_filter import (
    MARGINS,
    PARAM_SOURCES,
    STATE_SOURCES,
    GainCodec,
    SafetyFilter,
)

__all__ = ["MARGINS", "PARAM_SOURCES", "STATE_SOURCES", "GainCodec", "SafetyFilter"]
