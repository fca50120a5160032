"""Keys of evaluation results kept on disk: what a bank rollout's numbers depend on.

One home for the digests behind `eval.fixed_cache` (the fixed gains' per-episode results,
reused across a study's cells) and the resumable bank rollout's partial file (`run_bank`
with `partial=`): a stored result is reused only under the key it was computed with.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path

import torch
from omegaconf import OmegaConf

#: the parts of the package a bank rollout's numbers depend on: the maths, systems,
#: filter, envs, models and the rollout itself. Entry points, reports, tools, docs, the
#: study runner and the packaged configs (which reach a rollout only through the config
#: it runs, itself in the key) are not: editing them keeps stored results valid.
NUMERICS = (
    "keys.py",
    "maths",
    "systems",
    "safety",
    "envs",
    "transforms",
    "modules",
    "algos",
    "evaluation/rollout.py",
    "evaluation/metrics.py",
    "evaluation/bank.py",
)


def _package_digest(parts: tuple[str, ...] | None = None) -> str:
    """SHA-256 of the package's code and packaged configs (or of the `parts`, paths
    relative to the package), and of the library versions."""
    import clarabel
    import numpy
    import tensordict
    import torchrl

    root = Path(__file__).resolve().parents[1]
    versions = (torch, torchrl, tensordict, numpy, clarabel)
    h = hashlib.sha256(" ".join(getattr(m, "__version__", "?") for m in versions).encode())
    files = sorted(p for p in root.rglob("*") if p.suffix in (".py", ".yaml") and p.is_file())
    for f in files:
        rel = f.relative_to(root).as_posix()
        if parts is not None and not any(rel == q or rel.startswith(q + "/") for q in parts):
            continue
        h.update(rel.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


#: taken when the package is imported (a run's start), so a result computed with the code
#: this process runs is never stored under the key of files edited since: the whole
#: package, and the part a rollout's numbers depend on (`NUMERICS`, used in the keys)
CODE_DIGEST = _package_digest()
NUMERICS_DIGEST = _package_digest(NUMERICS)


def file_digest(path: str) -> str:
    """SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def module_digest(module) -> str:
    """SHA-256 of a module's tensors (parameters and buffers, with their names, dtypes and
    shapes): a policy's identity for a stored rollout."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def bank_key(cfg, **extra) -> str:
    """The key of a bank rollout's results under `cfg` (20 hex digits).

    It covers everything the rollout reads besides the policy: the task and filter
    configs, the device, the thread count, whether the compiled DA product is in use, the
    bank (cases, seed, a bank file's bytes), the package's numerical code (`NUMERICS`) and
    library versions as imported by this process, the code of a task registered outside the package
    (`task.module`), and the `extra` entries (e.g. the policy's digest).
    """
    from safe_metarl.envs import get_task
    from safe_metarl.maths import da_native

    bank_file = cfg.eval.get("bank_file")
    spec = get_task(str(cfg.task.name))
    external = None
    if spec.external:
        import importlib

        mod = importlib.import_module(spec.module)
        external = file_digest(str(mod.__file__)) if getattr(mod, "__file__", None) else spec.module
    blob = {
        "task": OmegaConf.to_container(cfg.task, resolve=True),
        "filter": OmegaConf.to_container(cfg.filter, resolve=True),
        "device": str(cfg.get("device", "cpu")),
        "threads": torch.get_num_threads(),
        "native_da": da_native.available(),
        "episodes": int(cfg.eval.episodes),
        "bank_seed": int(cfg.eval.bank_seed),
        "bank_file": None if not bank_file else file_digest(str(bank_file)),
        "code": NUMERICS_DIGEST,
        "external_task": external,
        **extra,
    }
    text = json.dumps(blob, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def bank_digest(bank) -> str:
    """SHA-256 of an `EvalBank`'s cases (initial states, parameters, seed)."""
    h = hashlib.sha256(str(bank.seed).encode())
    for name, t in [("x0", bank.x0), *sorted(bank.params.items())]:
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_atomic(obj, path: Path, what: str) -> bool:
    """`torch.save(obj)` to `path` through a temporary file of its own in the same folder,
    renamed over it (a kill never leaves a torn file, two writers never share one). A
    failure warns (`what` names the file's role) and returns `False`: a stored result is an
    aid, never a reason to fail the run that computed it."""
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        os.close(fd)
        torch.save(obj, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        tmp = None
        return True
    except OSError as exc:
        warnings.warn(f"{what}: could not write {path}: {exc}", stacklevel=3)
        return False
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
