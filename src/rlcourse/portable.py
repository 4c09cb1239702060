"""Objects that can be rebuilt on the other side of the grader's bridge from plain data.

This module holds no transport and no answers, so the domain model (:mod:`rlcourse.mdp`,
:mod:`rlcourse.sampling`) and the helpers that checks hand to student code
(:mod:`rlcourse.probes`) can depend on it, and the student's kernel may import it while it is
graded.

Two directions, two rules:

* **grader to kernel.** A check may hand student code any :class:`Portable` object. It travels
  as the name of its class and its constructor arguments, and the kernel rebuilds it. The
  class must live in a module the sandboxed kernel can import: a subclass defined in the
  checks (say, one that adds an oracle) travels as its nearest base class that lives outside
  them (:func:`wire_class`).
* **kernel to grader.** The grader rebuilds only the classes in :data:`RETURNABLE`, looked up
  by a short name in that fixed table, from fields that are plain data. It never imports or
  resolves a name the kernel sends.
"""

from __future__ import annotations

from typing import Any

__all__ = ["RETURNABLE", "CheckFailure", "Portable", "Record", "fail", "grader_only", "registered",
           "wire_class", "wire_name"]

# Modules that the grading sandbox hides from the student's kernel: a Portable class defined
# there cannot be rebuilt in the kernel, so it travels as its nearest base class outside them.
GRADER_ONLY = ("rlcourse.checks", "rlcourse.grading", "_rlcourse_hidden")

# What the kernel may send back as a rebuilt object: short name -> "module:qualname". The
# grader imports these modules itself (they are fixed here, never taken from the kernel).
RETURNABLE: dict[str, str] = {
    "Batch": "rlcourse.sampling:Batch",
    "TabularMDP": "rlcourse.mdp:TabularMDP",
}

_REGISTRY: dict[str, type] = {}


class CheckFailure(Exception):
    """Raised inside a check (or a helper it handed to student code) to fail it with a message
    meant for the student, and, when the check recognized the mistake, its id."""

    def __init__(self, message: str = "", mistake: str | None = None):
        super().__init__(message)
        self.mistake = mistake


def fail(message: str, mistake: str | None = None) -> None:
    """Fail the running check with ``message``; ``mistake`` names the mistake recognized
    (``"ignores_gamma"``), which the verdict carries as ``"labNN.check/ignores_gamma"``."""
    raise CheckFailure(message, mistake)


def grader_only(module: str) -> bool:
    """Whether ``module`` is one the grading sandbox hides from the student's kernel."""
    return any(module == m or module.startswith(m + ".") for m in GRADER_ONLY)


class Portable:
    """A check's helper object (a policy, an objective, a recording wrapper) that can be
    rebuilt on the other side of the bridge from data.

    A subclass stores its constructor arguments through :meth:`portable_args` and names in
    ``sync`` the attributes that change while student code uses it (a call counter, the seeds
    it saw); those travel back after each call.

    Over the bridge each call rebuilds the object from its arguments and synced attributes, so
    any other state starts afresh every call (in a notebook it persists): a check that needs
    state across calls must name it in ``sync``, or use a fresh object per call. Two arguments
    that are the same object arrive as two objects.
    """

    sync: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _REGISTRY[f"{cls.__module__}:{cls.__qualname__}"] = cls

    def portable_args(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this object."""
        raise NotImplementedError(f"{type(self).__name__} must define portable_args()")


def wire_class(cls: type) -> type:
    """The class an object of ``cls`` is rebuilt as in the kernel: ``cls`` itself, or its
    nearest :class:`Portable` base that lives outside the grader-only modules."""
    for base in cls.__mro__:
        if isinstance(base, type) and issubclass(base, Portable) and base is not Portable \
                and not grader_only(base.__module__) and "<" not in base.__qualname__:
            return base
    raise TypeError(f"{cls.__qualname__} is defined in {cls.__module__}, which the student's "
                    "kernel cannot import while it is graded, and has no portable base class "
                    "outside it: define it in rlcourse.probes")


def wire_name(cls: type) -> str:
    """``"module:qualname"`` of :func:`wire_class`."""
    base = wire_class(cls)
    return f"{base.__module__}:{base.__qualname__}"


def registered(name: str) -> type | None:
    """The Portable class registered under ``"module:qualname"``, if it has been imported."""
    return _REGISTRY.get(name)


class Record:
    """Plain data standing in for an object the student returned (a Trajectory, a CEMResult)."""

    def __init__(self, type_name: str, fields: dict[str, Any]):
        self.__dict__.update(fields)
        self._type_name = type_name

    def __repr__(self) -> str:
        fields = ", ".join(k for k in self.__dict__ if k != "_type_name")
        return f"<{self._type_name} with {fields}>"

    def __len__(self) -> int:
        if "rewards" in self.__dict__:
            import numpy as np

            return int(np.shape(self.__dict__["rewards"])[0])
        raise TypeError(f"{self._type_name} has no length")
