"""The safety QP's backends by name: `filter.qp: batched | enumerate | clarabel`.

The backends import the problem types of [`safe_metarl.safety.qp`][safe_metarl.safety.qp] and
nothing above them; this registry sits on top of all three, so the QP modules import one way
(`qp` <- `qp_batched` <- `qp_active` <- `qp_backends`).
"""

from __future__ import annotations

from safe_metarl.safety.qp import ClarabelBackend
from safe_metarl.safety.qp_active import ActiveSetBackend
from safe_metarl.safety.qp_batched import EnumerationBackend

__all__ = ["BACKENDS", "make_qp_backend"]

#: backend name -> class (keyword arguments go to its constructor)
BACKENDS = {
    "clarabel": ClarabelBackend,
    "batched": ActiveSetBackend,
    "enumerate": EnumerationBackend,
}


def make_qp_backend(name: str, **kwargs):
    """Build a QP backend by name (`qp=batched|enumerate|clarabel`)."""
    if name not in BACKENDS:
        raise ValueError(f"unknown QP backend {name!r}; valid choices: {sorted(BACKENDS)}")
    return BACKENDS[name](**kwargs)
