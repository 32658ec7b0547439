"""What a resumed run may change: its settings are the checkpoint's, unless overridden.

``--resume`` continues a run exactly: a resumed run equals an uninterrupted one. A
setting that would make it another run (batch size, learning rate, seed, clipping,
augmentation, the model's shape) is refused, naming each change, unless the command
line says ``--override``; then the changes are recorded in the checkpoints' meta and in
``run.json`` (``overrides``: one entry per resume, with the epoch it took effect).
Raising ``--epochs`` (train longer; the LR schedule is stretched over the new total)
and the data-loader worker count (no effect on the result) are always allowed.

The command line sets the policy for the trainer it calls with ``allow_overrides``;
``Trainer.resume`` applies it through ``resume_overrides``.
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar

from ..config import Config
from ..validate import InputError, describe

#: (section, field) a resume may change without --override.
FREE_ON_RESUME = {("train", "epochs"), ("train", "num_workers")}

_ALLOW: ContextVar[bool] = ContextVar("bevgs_resume_overrides", default=False)


class ResumeError(InputError):
    """A resume asked for other settings than the run was trained with."""


@contextmanager
def allow_overrides(allow: bool):
    """Within this block, a resume with changed settings is accepted (and recorded) when ``allow``."""
    token = _ALLOW.set(bool(allow))
    try:
        yield
    finally:
        _ALLOW.reset(token)


def config_changes(trained: Config, asked: Config) -> dict[str, list]:
    """``{"section.field": [trained, asked]}`` for every setting that differs, except ``FREE_ON_RESUME``."""
    a, b = trained.to_dict(), asked.to_dict()
    changes = {}
    for section in ("data", "model", "train"):
        for name in sorted(set(a.get(section, {})) | set(b.get(section, {}))):
            if (section, name) in FREE_ON_RESUME:
                continue
            old, new = a.get(section, {}).get(name), b.get(section, {}).get(name)
            if old != new:
                changes[f"{section}.{name}"] = [old, new]
    return changes


def resume_overrides(ckpt: dict, asked: Config, path) -> list[dict]:
    """The run's override history after resuming ``ckpt`` (a loaded checkpoint, its
    ``config`` a Config) with the settings ``asked``. Raises ResumeError for changed
    settings unless ``allow_overrides`` is in force."""
    history = list(ckpt.get("meta", {}).get("overrides", []))
    changes = config_changes(ckpt["config"], asked)
    if not changes:
        return history
    listed = ", ".join(f"{k} {describe(o)} -> {describe(n)}" for k, (o, n) in changes.items())
    if not _ALLOW.get():
        raise ResumeError(f"{path}: --resume with other settings than the run was trained with ({listed}); "
                          "a resumed run continues the same run. Pass --override to continue with these settings "
                          "(recorded in run.json), or drop the options")
    return history + [{"epoch": int(ckpt.get("epoch", 0)), "changes": changes}]
