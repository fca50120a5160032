"""`ConfigError` and the entry points' handling of it (light: no torch, no Hydra).

Every entry point (`train`, `evaluate`, `report`, `bench`) wraps its `main` in
`exits_on_config_error`: a config mistake prints one line per mistake on stderr, no
traceback, and exits with status 2 (argparse's status for usage errors).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterable

#: exit status of a config mistake (as argparse's usage errors)
EXIT_CONFIG_ERROR = 2


class ConfigError(ValueError):
    """A config that cannot run; each message names the key(s) and what to do.

    Args:
        errors: one message, or several (one per mistake).
        header: prefix of each message (`"invalid config"`), or `None`.
    """

    def __init__(self, errors: str | Iterable[str], header: str | None = None):
        self.errors = [errors] if isinstance(errors, str) else list(errors)
        self.header = header
        super().__init__(self._text())

    def _text(self) -> str:
        if self.header is None:
            return "; ".join(self.errors)
        if len(self.errors) == 1:
            return f"{self.header}: {self.errors[0]}"
        return f"{self.header}:\n  - " + "\n  - ".join(self.errors)

    def lines(self) -> list[str]:
        """One line per mistake, as the entry points print them."""
        pre = f"{self.header}: " if self.header else ""
        return [pre + " ".join(e.split()) for e in self.errors]


def exits_on_config_error(fn: Callable) -> Callable:
    """Decorate an entry point's `main`: a `ConfigError` prints `error: ...` (one line
    per mistake) on stderr, no traceback, and exits with status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ConfigError as e:
            for line in e.lines():
                print(f"error: {line}", file=sys.stderr)
            raise SystemExit(EXIT_CONFIG_ERROR) from None

    return wrapper
