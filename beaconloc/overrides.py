"""``--set FIELD=VALUE``: change one tunable of a strategy's preset from the command line.

So that an experiment on a part of the filter (a switch that no preset turns on yet, a
threshold) runs through the project's own commands (``evaluate``, ``bench worlds``,
``bench real``) and its figures have a command anyone can repeat, instead of a script
outside the repository. The fields are :class:`~server.core.localizer_config.LocalizerConfig`'s
and, with a dot, those of its parts:

- ``unseen=on`` turns a part on with its defaults; ``beacon_evidence=off`` turns it off;
- ``beacon_evidence.threshold=8`` sets a field of a part (turning it on first if off);
- ``odometry_inflation=1.5``, ``joint_gate=false``, ``reset_blur=none``: numbers, booleans
  and None; a tuple as ``0.1,0.035``.

Nothing is evaluated as code: a value is a number, a boolean, ``none``/``off``,
``on``, or a comma-separated tuple of numbers. An unknown field, a value of the wrong
kind, or a value the part itself refuses is an error that names the setting.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:  # (a command's --help imports this module and must not load numpy)
    from server.core.localizer_config import LocalizerConfig

C = TypeVar("C")

MAX_OVERRIDES = 32
"""At most this many settings per command."""


class OverrideError(ValueError):
    """A ``--set`` setting that cannot be applied (the message names it)."""


def _part_class(owner: type, name: str) -> type | None:
    """The dataclass a field of ``owner`` holds (``X`` or ``X | None``), or None."""
    hints = typing.get_type_hints(owner)
    hint = hints[name]
    for arg in (hint, *typing.get_args(hint)):
        if dataclasses.is_dataclass(arg) and isinstance(arg, type):
            return arg
    return None


def _scalar(text: str, setting: str) -> Any:
    low = text.strip().lower()
    if low in ("none", "off", "null"):
        return None
    if low in ("true", "yes"):
        return True
    if low in ("false", "no"):
        return False
    if "," in low:
        return tuple(_number(part, setting) for part in low.split(","))
    return _number(low, setting)


def _number(text: str, setting: str) -> int | float:
    try:
        value: int | float = int(text)
    except ValueError:
        try:
            value = float(text)
        except ValueError:
            raise OverrideError(
                f"--set {setting}: {text!r} is not a number, a boolean, none/off, on, "
                "or a comma-separated tuple of numbers"
            ) from None
    if isinstance(value, float) and not math.isfinite(value):
        raise OverrideError(f"--set {setting}: {text!r} is not a finite number")
    return value


def _apply(obj: C, path: list[str], text: str, setting: str) -> C:
    cls = type(obj)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    head = path[0]
    if head not in names:
        known = ", ".join(sorted(names))
        raise OverrideError(f"--set {setting}: {cls.__name__} has no field {head!r} ({known})")
    part = _part_class(cls, head)
    current = getattr(obj, head)
    if len(path) > 1:
        if part is None:
            raise OverrideError(f"--set {setting}: {head!r} has no fields to set")
        inner = current if current is not None else part()
        value: Any = _apply(inner, path[1:], text, setting)
    elif part is not None and text.strip().lower() == "on":
        value = current if current is not None else part()
    else:
        value = _scalar(text, setting)
        if part is not None and value is not None:
            raise OverrideError(f"--set {setting}: {head!r} takes on, off or a field (a dot)")
        if isinstance(current, bool) and not isinstance(value, bool):
            raise OverrideError(f"--set {setting}: {head!r} is true or false")
        if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
    try:
        return dataclasses.replace(obj, **{head: value})  # type: ignore[type-var]
    except (TypeError, ValueError) as exc:
        raise OverrideError(f"--set {setting}: {exc}") from None


def apply_overrides(config: LocalizerConfig, settings: typing.Sequence[str]) -> LocalizerConfig:
    """``config`` with each ``FIELD=VALUE`` of ``settings`` applied in order (see the
    module docstring); raises :class:`OverrideError`."""
    if len(settings) > MAX_OVERRIDES:
        raise OverrideError(f"--set: at most {MAX_OVERRIDES} settings, got {len(settings)}")
    for setting in settings:
        if len(setting) > 200 or "=" not in setting:
            raise OverrideError(f"--set {setting[:200]!r}: expected FIELD=VALUE")
        key, text = setting.split("=", 1)
        path = key.strip().split(".")
        if not all(p.isidentifier() for p in path):
            raise OverrideError(f"--set {setting}: {key!r} is not a field name")
        config = _apply(config, path, text, setting)
    return config


def add_argument(p: Any) -> None:
    """The ``--set FIELD=VALUE`` option (repeatable) on an argparse parser ``p``."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="change one tunable of the strategy's preset (repeatable; not for ekf): a field "
        "of LocalizerConfig or, with a dot, of one of its parts, e.g. unseen=on, "
        "beacon_evidence=off, beacon_evidence.threshold=8, odometry_inflation=1.5",
    )


def check(settings: typing.Sequence[str]) -> str | None:
    """The error of ``settings`` applied to the default configuration, or None (so a
    command can refuse them before it starts any run)."""
    from server.core.localizer_config import LocalizerConfig

    try:
        apply_overrides(LocalizerConfig(), settings)
    except OverrideError as exc:
        return str(exc)
    return None
