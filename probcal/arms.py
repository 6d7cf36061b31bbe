"""Built-in arm models, and arms named either by a built-in name or by an ``arm.yaml`` path.

The built-in models are package data, ``probcal/arms/<name>.yaml``, each a docs/format.md
``arm.yaml`` (units m and deg) with a ``limits: [low, high]`` key per joint (the joint
reading's range, in the file's units). Each file names where its numbers come from in a
top-level ``# source: ...`` comment line; docs/arms.md says more.

A name given to :func:`resolve_arm` is read as a path when it looks like one (it is a
``Path``, contains a path separator, or ends in ``.yaml``/``.yml``), else as a built-in
name, else as a path if such a file or folder exists. A folder means its ``arm.yaml``.
Every failure is a :class:`~probcal.errors.ProbcalError` with a one-line message.
"""
from __future__ import annotations

import functools
import os
from importlib import resources
from pathlib import Path

import yaml

from probcal.errors import ProbcalError
from probcal.model.arm import Arm, ModelError
from probcal.units import UnitError

_SUFFIX = ".yaml"
_SOURCE_TAG = "# source:"


def _arm_dir():
    return resources.files("probcal").joinpath("arms")


def list_arms() -> list[str]:
    """Names of the built-in arms, sorted."""
    return sorted(p.name[:-len(_SUFFIX)] for p in _arm_dir().iterdir()
                  if p.is_file() and p.name.endswith(_SUFFIX))


def _check_name(name: str) -> str:
    names = list_arms()
    if name not in names:
        raise ProbcalError(None, f"unknown built-in arm {name!r} "
                                 f"(built-in arms: {', '.join(names)})")
    return name


def arm_yaml(name: str) -> str:
    """The text of built-in arm ``name``'s ``arm.yaml``, comments included."""
    return _arm_dir().joinpath(_check_name(name) + _SUFFIX).read_text(encoding="utf-8")


def _parse(text: str, file) -> Arm:
    """An Arm from ``arm.yaml`` text; errors as ProbcalError naming ``file``."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or "syntax error"
        raise ProbcalError(file, f"not valid YAML ({problem}{where})") from None
    try:
        return Arm.from_dict(data)
    except (ModelError, UnitError) as e:
        raise ProbcalError(file, str(e)) from None


@functools.lru_cache(maxsize=None)
def _builtin(name: str) -> Arm:
    return _parse(arm_yaml(name), f"built-in arm {name}")


def builtin_arm(name: str) -> Arm:
    """The built-in arm ``name`` (SI inside; ``arm.units`` is its file's, m and deg).

    Raises ProbcalError listing the built-in names for an unknown one.
    """
    return _builtin(_check_name(str(name)))


def _looks_like_path(s: str) -> bool:
    seps = {os.sep, "/"} | ({os.altsep} if os.altsep else set())
    return any(c in s for c in seps) or s.lower().endswith((".yaml", ".yml"))


def read_arm_file(path) -> Arm:
    """Read an ``arm.yaml`` (or a folder holding one) as datasets do
    (:func:`probcal.dataset.load_arm`)."""
    from probcal.dataset import load_arm
    path = Path(path)
    return load_arm(path / "arm.yaml" if path.is_dir() else path)


def resolve_arm(name_or_path) -> Arm:
    """A built-in arm by name, or the arm of an ``arm.yaml`` path (see module docstring);
    an :class:`Arm` is returned as it is."""
    if isinstance(name_or_path, Arm):
        return name_or_path
    if isinstance(name_or_path, Path):
        return read_arm_file(name_or_path)
    s = str(name_or_path)
    if _looks_like_path(s):
        return read_arm_file(s)
    if s in list_arms():
        return builtin_arm(s)
    if Path(s).exists():
        return read_arm_file(s)
    raise ProbcalError(None, f"unknown arm {s!r}: not a built-in arm "
                             f"({', '.join(list_arms())}) and no such file")


def arm_source(name: str) -> str:
    """The ``# source:`` comment of built-in arm ``name`` ('' if it has none)."""
    for line in arm_yaml(name).splitlines():
        if line.startswith(_SOURCE_TAG):
            return line[len(_SOURCE_TAG):].strip()
    return ""


def arm_info(name: str) -> dict:
    """Summary of built-in arm ``name``.

    Keys: ``name``, ``dof``, ``joints`` (joint names), ``types`` (per joint
    'revolute'|'prismatic'), ``links`` (per joint 'DH'|'Hayati'), ``source`` (where the
    numbers come from).
    """
    arm = builtin_arm(name)
    return {
        "name": name,
        "dof": arm.n,
        "joints": arm.joint_names,
        "types": [j.type for j in arm.joints],
        "links": ["Hayati" if j.is_hayati else "DH" for j in arm.joints],
        "source": arm_source(name),
    }
