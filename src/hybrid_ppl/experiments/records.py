"""What every experiment records beside its numbers: machine, library versions, XLA compile
seconds, and JSON files written atomically (an interrupted run never leaves half a file)."""

from __future__ import annotations

import contextlib
import json
import os
import platform
from pathlib import Path

import jax

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def compile_seconds():
    """Seconds XLA spent compiling inside the block: ``with compile_seconds() as c: ...;
    c[0]``."""
    total = [0.0]

    def listen(event, duration, **kw):
        if event == _COMPILE_EVENT:
            total[0] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield total
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def machine() -> dict:
    return {"processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version()}


def versions() -> dict:
    from importlib.metadata import version
    out = {}
    for name in ("hybrid-ppl", "jax", "numpyro", "flax", "optax", "tinygp", "numpy", "crocoddyl",
                 "rejax"):
        try:
            out[name] = version(name)
        except Exception:  # not installed
            out[name] = None
    return out


def check_names(arg: str, names, known) -> list:
    """``list(names)``, or a ValueError naming ``arg`` and the first unknown name."""
    names = list(names)
    for n in names:
        if n not in known:
            raise ValueError(f"{arg}: unknown {n!r}; expected some of {tuple(known)}")
    return names


def load(path) -> dict:
    with open(path) as fh:
        return json.load(fh)


def write_json(path: Path, result: dict) -> None:
    tmp = Path(path).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, path)
