"""A data-only bridge between a trusted grader and the student's kernel.

The grader runs the checks in its own process. When a check calls a student's function, the
call crosses to the kernel as JSON: arrays as base64 bytes with dtype and shape, envs as
gymnasium specs, seeded generators as their state, and the check's own helper objects as
:class:`Portable` constructor arguments, rebuilt in the kernel from the library's own classes.
The kernel runs the student's function and sends back only data of the same kinds. Nothing is
ever unpickled, so nothing the kernel produces can run code in the grader, and whatever the
kernel patches (numpy, asserts, IPython hooks) can only change the answers it sends, which
the grader then checks itself.

The same codec serves a loopback (:class:`LoopbackBridge`), so tests can run every check
through the exact encode/decode path without a kernel.
"""

from __future__ import annotations

import base64
import importlib
import json
import math
import sys
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "MIME",
    "BridgeError",
    "LoopbackBridge",
    "Portable",
    "Record",
    "RemoteCallable",
    "RemoteObject",
    "StudentError",
    "decode",
    "encode",
    "serve",
]

MIME = "application/vnd.rlcourse.bridge+json"
_NUMERIC_KINDS = set("biufc")
_PORTABLE: dict[str, type] = {}


class BridgeError(RuntimeError):
    """The other side sent something the codec does not accept, or the call never returned."""


class StudentError(Exception):
    """The student's code raised; carries the type name, the message and where it happened."""

    def __init__(self, type_name: str, message: str, where: str = ""):
        super().__init__(f"{type_name}: {message}")
        self.type_name = type_name
        self.message = message
        self.where = where


class Portable:
    """A check's helper object (a policy, an objective, a recording wrapper) that can be
    rebuilt on the other side of the bridge from data.

    A subclass stores its constructor arguments through :meth:`portable_args` and names in
    ``sync`` the attributes that change while student code uses it (a call counter, the seeds
    it saw); those travel back after each call. Only classes defined in the ``rlcourse``
    package are portable, because the kernel must be able to import them.

    Over the bridge each call rebuilds the object from its arguments and synced attributes, so
    any other state starts afresh every call (in a notebook it persists): a check that needs
    state across calls must name it in ``sync``, or use a fresh object per call. Two arguments
    that are the same object arrive as two objects.
    """

    sync: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _PORTABLE[f"{cls.__module__}:{cls.__qualname__}"] = cls

    def portable_args(self) -> dict[str, Any]:
        """The keyword arguments that rebuild this object."""
        raise NotImplementedError(f"{type(self).__name__} must define portable_args()")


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
            return int(np.shape(self.__dict__["rewards"])[0])
        raise TypeError(f"{self._type_name} has no length")


def _ndarray_to_data(array: np.ndarray) -> dict:
    if array.dtype.kind not in _NUMERIC_KINDS:
        raise BridgeError(f"arrays of dtype {array.dtype} cannot cross the bridge")
    shape = list(array.shape)  # np.ascontiguousarray would turn a 0-d array into 1-d
    return {"__ndarray__": base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii"),
            "dtype": array.dtype.str, "shape": shape}


def _ndarray_from_data(data: dict) -> np.ndarray:
    dtype = np.dtype(data["dtype"])
    if dtype.kind not in _NUMERIC_KINDS:
        raise BridgeError(f"refusing an array of dtype {dtype}")
    shape = tuple(int(n) for n in data["shape"])
    raw = base64.b64decode(data["__ndarray__"], validate=True)
    if len(raw) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise BridgeError("an array's bytes do not match its shape")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def encode(obj: Any, handles: dict[int, Any] | None = None, *, records: bool = True) -> Any:
    """Turn a value into JSON-able data.

    Args:
        obj: the value.
        handles: where the kernel side keeps objects it hands out by reference.
        records: allow plain objects to become :class:`Record` data.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int) and not isinstance(obj, bool):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else {"__float__": repr(obj)}
    if isinstance(obj, np.generic):
        return {"__npscalar__": _ndarray_to_data(np.asarray(obj))}
    if isinstance(obj, np.ndarray):
        return _ndarray_to_data(obj)
    if isinstance(obj, (list, tuple)):
        items = [encode(x, handles, records=records) for x in obj]
        return {"__tuple__": items} if isinstance(obj, tuple) else items
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj):
            raise BridgeError("only dicts with string keys cross the bridge")
        return {"__dict__": {k: encode(v, handles, records=records) for k, v in obj.items()}}
    if isinstance(obj, RemoteObject):
        return {"__handle__": obj.handle}
    if isinstance(obj, Portable):
        name = f"{type(obj).__module__}:{type(obj).__qualname__}"
        return {"__portable__": name, "args": encode(obj.portable_args(), handles),
                "sync": encode({k: getattr(obj, k) for k in obj.sync}, handles)}
    if isinstance(obj, np.random.Generator):
        return {"__generator__": encode(obj.bit_generator.state, handles)}
    module = type(obj).__module__.split(".")[0]
    if module == "torch":
        import torch

        if isinstance(obj, torch.Tensor):
            array = obj.detach().cpu()
            return {"__tensor__": _ndarray_to_data(array.numpy()), "dtype": str(array.dtype),
                    "requires_grad": bool(obj.requires_grad)}
        if isinstance(obj, torch.Generator):
            return {"__torch_generator__": _ndarray_to_data(obj.get_state().numpy())}
        if isinstance(obj, torch.dtype):
            return {"__torch_dtype__": str(obj)}
    if module == "gymnasium":
        import gymnasium as gym

        if isinstance(obj, gym.Env):
            if obj.spec is None:
                raise BridgeError("an env without a spec cannot cross the bridge")
            return {"__env__": obj.spec.to_json()}
    if callable(obj) and getattr(obj, "__module__", "").startswith("rlcourse.") and \
            "<" not in getattr(obj, "__qualname__", "<"):
        return {"__function__": f"{obj.__module__}:{obj.__qualname__}"}
    # Kernel side: what can't travel as data (an object the student made, a torch module)
    # goes back by reference, and the grader calls its methods over the bridge.
    if handles is not None and (not records or callable(obj)):
        handles[id(obj)] = obj
        return {"__handle__": id(obj)}
    if records and hasattr(obj, "__dict__") and not callable(obj):
        fields = {k: v for k, v in vars(obj).items() if not k.startswith("_")}
        return {"__record__": type(obj).__name__,
                "fields": encode(fields, handles, records=records)}
    raise BridgeError(f"a {type(obj).__name__} cannot cross the bridge")


def _resolve(name: str, table: dict[str, type] | None = None):
    module_name, _, qualname = name.partition(":")
    if not module_name.startswith("rlcourse.") and module_name != "rlcourse":
        raise BridgeError(f"refusing to import {name!r}: only rlcourse objects cross the bridge")
    if table is not None and name in table:
        return table[name]
    module = importlib.import_module(module_name)
    obj = module
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def decode(data: Any, handles: dict[int, Any] | None = None, bridge: Any = None) -> Any:
    """The inverse of :func:`encode`.

    Args:
        data: JSON-able data.
        handles: objects the kernel side handed out, by id (kernel side).
        bridge: where a handle points, to make :class:`RemoteObject` proxies (grader side).
    """
    if data is None or isinstance(data, (bool, int, float, str)):
        return data
    if isinstance(data, list):
        return [decode(x, handles, bridge) for x in data]
    if not isinstance(data, dict):
        raise BridgeError(f"unexpected {type(data).__name__} in bridge data")
    if "__float__" in data:
        return float(data["__float__"])
    if "__ndarray__" in data:
        return _ndarray_from_data(data)
    if "__npscalar__" in data:
        return _ndarray_from_data(data["__npscalar__"])[()]
    if "__tuple__" in data:
        return tuple(decode(x, handles, bridge) for x in data["__tuple__"])
    if "__dict__" in data:
        return {str(k): decode(v, handles, bridge) for k, v in data["__dict__"].items()}
    if "__record__" in data:
        return Record(str(data["__record__"]), decode(data["fields"], handles, bridge))
    if "__tensor__" in data:
        import torch

        array = _ndarray_from_data(data["__tensor__"])
        tensor = torch.from_numpy(array)
        return tensor.requires_grad_(True) if data.get("requires_grad") else tensor
    if "__torch_generator__" in data:
        import torch

        generator = torch.Generator()
        generator.set_state(torch.from_numpy(_ndarray_from_data(data["__torch_generator__"])))
        return generator
    if "__torch_dtype__" in data:
        import torch

        return getattr(torch, data["__torch_dtype__"].removeprefix("torch."))
    if "__generator__" in data:
        state = decode(data["__generator__"], handles, bridge)
        bit_generator = getattr(np.random, state["bit_generator"])()
        bit_generator.state = state
        return np.random.Generator(bit_generator)
    if "__env__" in data:
        import gymnasium as gym

        return gym.make(gym.envs.registration.EnvSpec.from_json(data["__env__"]))
    if "__portable__" in data:
        cls = _resolve(str(data["__portable__"]), _PORTABLE)
        if not (isinstance(cls, type) and issubclass(cls, Portable)):
            raise BridgeError(f"{data['__portable__']} is not a portable class")
        obj = cls(**decode(data["args"], handles, bridge))
        for key, value in decode(data["sync"], handles, bridge).items():
            setattr(obj, key, value)
        return obj
    if "__function__" in data:
        return _resolve(str(data["__function__"]))
    if "__handle__" in data:
        if handles is not None:
            if data["__handle__"] not in handles:
                raise BridgeError("a handle to an object that no longer exists")
            return handles[data["__handle__"]]
        return RemoteObject(bridge, int(data["__handle__"]))
    raise BridgeError(f"unknown bridge data with keys {sorted(data)}")


# --------------------------------------------------------------------------------------------
# The kernel side
# --------------------------------------------------------------------------------------------

_KERNEL_HANDLES: dict[int, Any] = {}


def _where(exc: BaseException) -> str:
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if not f.filename.endswith("bridge.py")]
    if not frames:
        return ""
    last = frames[-1]
    code = f": `{last.line.strip()}`" if last.line else ""
    return f" (line {last.lineno}{code})"


def _portables(value: Any, out: list) -> None:
    if isinstance(value, Portable):
        out.append(value)
    elif isinstance(value, (list, tuple)):
        for item in value:
            _portables(item, out)
    elif isinstance(value, dict):
        for item in value.values():
            _portables(item, out)


def handle_request(request: dict, namespace: dict) -> dict:
    """Run one request in ``namespace`` and return the response (no I/O)."""
    nonce = request.get("nonce")
    try:
        args = decode(request.get("args", []), _KERNEL_HANDLES)
        kwargs = decode(request.get("kwargs", {"__dict__": {}}), _KERNEL_HANDLES)
        target = request["target"]
        if "handle" in target:
            owner = _KERNEL_HANDLES.get(int(target["handle"]))
            if owner is None:
                raise BridgeError("a handle to an object that no longer exists")
            fn = getattr(owner, str(target["method"]))
        else:
            name = str(target["name"])
            if name not in namespace:
                raise NameError(f"name {name!r} is not defined")
            fn = namespace[name]
        op = request.get("op", "call")
        if op == "call":
            value = fn(*args, **kwargs)
            by_reference = isinstance(fn, type) or request.get("by_reference", False)
            if by_reference:
                _KERNEL_HANDLES[id(value)] = value
                encoded = {"__handle__": id(value)}
            else:
                encoded = encode(value, _KERNEL_HANDLES)
        elif op == "grad":
            encoded = encode(_gradient(fn, args, request), _KERNEL_HANDLES)
        else:
            raise BridgeError(f"unknown op {op!r}")
        portables: list = []
        _portables((args, kwargs), portables)
        sync = [encode({k: getattr(p, k) for k in p.sync}) for p in portables]
        return {"nonce": nonce, "ok": True, "value": encoded, "sync": sync}
    except Exception as exc:  # the student's code (or the request) failed: report it as data
        return {"nonce": nonce, "ok": False, "error": {
            "type": type(exc).__name__, "message": str(exc)[:2000], "where": _where(exc)}}


def _gradient(cls: Callable, params: tuple, request: dict) -> tuple:
    """Gradients of ``sum(cls(*params).<method>(*method_args))`` with respect to ``params``."""
    import torch

    leaves = [torch.as_tensor(p).detach().clone().requires_grad_(True) for p in params]
    method_args = decode(request.get("method_args", []), _KERNEL_HANDLES)
    extra_args = decode(request.get("extra_args", []), _KERNEL_HANDLES)
    out = getattr(cls(*leaves, *extra_args), str(request["method"]))(*method_args)
    if not isinstance(out, torch.Tensor) or not out.requires_grad:
        return (None,) * len(leaves)
    grads = torch.autograd.grad(out.sum(), leaves, allow_unused=True)
    return tuple(None if g is None else g.detach() for g in grads)


def serve(request_json: str) -> None:
    """Kernel entry point: answer one request as a display message of type :data:`MIME`."""
    from IPython.display import publish_display_data

    main = sys.modules["__main__"].__dict__
    try:
        request = json.loads(request_json)
        response = handle_request(request, main)
    except Exception as exc:  # a malformed request: still answer in data
        response = {"nonce": None, "ok": False,
                    "error": {"type": type(exc).__name__, "message": str(exc), "where": ""}}
    publish_display_data({MIME: response})


# --------------------------------------------------------------------------------------------
# The grader side
# --------------------------------------------------------------------------------------------


class RemoteCallable:
    """A student's function (or a method of an object the kernel holds), called over a bridge."""

    def __init__(self, bridge: Any, name: str | None = None, handle: int | None = None,
                 method: str | None = None):
        self.bridge, self.name, self.handle, self.method = bridge, name, handle, method

    def _target(self) -> dict:
        if self.handle is not None:
            return {"handle": self.handle, "method": self.method}
        return {"name": self.name}

    def __call__(self, *args, **kwargs):
        return self.bridge.request({"op": "call", "target": self._target()}, args, kwargs)

    def gradient(self, params: tuple, method: str, method_args: tuple,
                 extra_args: tuple = ()) -> tuple:
        """Autograd in the kernel: gradients of
        ``sum(self(*params, *extra_args).method(*method_args))`` w.r.t. ``params``."""
        return self.bridge.request(
            {"op": "grad", "target": self._target(), "method": method,
             "method_args": encode(tuple(method_args)), "extra_args": encode(tuple(extra_args))},
            tuple(params), {})

    def __repr__(self) -> str:
        return f"<remote {self.name or self.method}>"


class RemoteObject:
    """An object that lives in the kernel (an instance of the student's class)."""

    def __init__(self, bridge: Any, handle: int):
        self._bridge, self._handle = bridge, handle

    @property
    def handle(self) -> int:
        return self._handle

    def __getattr__(self, name: str) -> RemoteCallable:
        if name.startswith("_"):
            raise AttributeError(name)
        return RemoteCallable(self._bridge, handle=self._handle, method=name)


class BridgeBase:
    """Encodes a request, hands it to :meth:`send`, and decodes the answer."""

    def send(self, request: dict) -> dict:
        raise NotImplementedError

    def request(self, request: dict, args: tuple, kwargs: dict):
        request = {**request, "args": encode(tuple(args)), "kwargs": encode(dict(kwargs))}
        response = self.send(request)
        if not isinstance(response, dict) or "ok" not in response:
            raise BridgeError("the kernel sent no well-formed answer")
        if not response["ok"]:
            error = response.get("error") or {}
            raise StudentError(str(error.get("type", "Error")), str(error.get("message", "")),
                               str(error.get("where", "")))
        portables: list = []
        _portables((tuple(args), dict(kwargs)), portables)
        for obj, state in zip(portables, response.get("sync", []), strict=False):
            values = decode(state) if isinstance(state, dict) else {}
            for key, value in (values.items() if isinstance(values, dict) else ()):
                if key in obj.sync:
                    setattr(obj, key, value)
        return decode(response["value"], bridge=self)

    def function(self, name: str) -> RemoteCallable:
        return RemoteCallable(self, name=name)


class LoopbackBridge(BridgeBase):
    """A bridge whose "kernel" is a namespace in this process, through the same JSON codec.

    Tests use it to run every check exactly as the grader would, without a kernel.
    """

    def __init__(self, namespace: dict):
        self.namespace = namespace

    def send(self, request: dict) -> dict:
        wire = json.loads(json.dumps(request))
        return json.loads(json.dumps(handle_request(wire, self.namespace)))
