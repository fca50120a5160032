"""Building an algorithm's settings dataclass from ``cfg.algo``, with the types checked.

Hydra passes whatever the command line says (``algo.lmbda=abc``, ``algo.epochs=2.5``,
``algo.privileged_critic=maybe``); a dataclass does not check its annotations, so a wrong
type would only fail deep inside training, or not at all. :func:`settings_from_cfg` checks
every field against its annotation and names the key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


#: annotation (as written, ``from __future__ import annotations``) -> (test, what it wants)
CHECKS = {
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "float": (_is_number, "a number"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "float | None": (lambda v: v is None or _is_number(v), "a number or null"),
    "float | list[float]": (
        lambda v: _is_number(v) or (isinstance(v, list) and all(_is_number(x) for x in v)),
        "a number or a list of numbers",
    ),
}


def check_value(key: str, value: Any, annotation: str) -> None:
    """Raise ``ValueError`` naming ``key`` if ``value`` does not fit ``annotation``."""
    test, want = CHECKS[annotation]
    if isinstance(value, DictConfig | ListConfig):
        value = OmegaConf.to_container(value, resolve=True)
    if not test(value):
        raise ValueError(f"{key} must be {want}, got {value!r}")


def settings_from_cfg(cls, cfg: Mapping, prefix: str = "algo"):
    """``cls(**fields of cfg)`` with every field's type checked, then ``validate()``d."""
    kw = {}
    for f in dataclasses.fields(cls):
        if f.name not in cfg:
            continue
        value = cfg[f.name]
        if isinstance(value, DictConfig | ListConfig):
            value = OmegaConf.to_container(value, resolve=True)
        check_value(f"{prefix}.{f.name}", value, str(f.type))
        kw[f.name] = float(value) if str(f.type) == "float" else value
    s = cls(**kw)
    s.validate()
    return s
