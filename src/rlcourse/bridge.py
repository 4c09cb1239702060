"""A data-only bridge between a trusted grader and the student's kernel.

The grader runs the checks in its own process. When a check calls a student's function, the
call crosses to the kernel as JSON, and the answer comes back as JSON. The two directions are
not alike:

* **grader to kernel** (:func:`decode_request`, run in the kernel): arrays, envs as gymnasium
  specs, seeded generators as their state, the checks' helper objects as :class:`Portable`
  constructor arguments, and handles to objects the kernel holds.
* **kernel to grader** (:func:`decode`, run in the grader): plain data only. Numbers, strings,
  lists, tuples and dicts; arrays and tensors of numeric dtypes; opaque handles to kernel
  objects; and records of the library's own types, rebuilt from plain fields through the fixed
  table :data:`rlcourse.portable.RETURNABLE`. Nothing the kernel sends is imported, called,
  made or looked up as an attribute path: envs and functions never travel back.

Nothing is ever unpickled. Whatever the kernel patches (numpy, asserts, IPython hooks, this
module) can only change the answers it sends, which the grader then checks itself. The grader
caps each reply in bytes before it decodes it (:data:`MAX_REPLY_BYTES`).

The same codec serves a loopback (:class:`LoopbackBridge`), so tests can run every check
through the exact encode/decode path without a kernel.
"""

from __future__ import annotations

import base64
import importlib
import json
import math
import re
import sys
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from rlcourse.portable import RETURNABLE, Portable, Record, grader_only, registered, wire_name

__all__ = [
    "MAX_REPLY_BYTES",
    "MIME",
    "BridgeError",
    "LoopbackBridge",
    "Portable",
    "Record",
    "RemoteCallable",
    "RemoteObject",
    "RemoteProbe",
    "StudentError",
    "bridge_of",
    "decode",
    "decode_request",
    "encode",
    "in_kernel",
    "serve",
]

MIME = "application/vnd.rlcourse.bridge+json"
# The largest reply the grader reads, in bytes of JSON. The largest a correct solution sends
# in any lab is under 1 MB; a bigger answer is refused with a message, never decoded.
MAX_REPLY_BYTES = 8 * 1024**2
# Strings from the kernel (error messages, record type names) are cut to this many characters.
MAX_TEXT = 2000
_NUMERIC_KINDS = set("biufc")
_DTYPE = re.compile(r"[<>|=]?[biufc][0-9]{1,2}")
_FIELD = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
_TORCH_DTYPES = ("float16", "bfloat16", "float32", "float64", "complex64", "complex128",
                 "uint8", "int8", "int16", "int32", "int64", "bool")
_MAX_DEPTH = 64


class BridgeError(RuntimeError):
    """The other side sent something the codec does not accept, or the call never returned."""


class StudentError(Exception):
    """The student's code raised; carries the type name, the message and where it happened."""

    def __init__(self, type_name: str, message: str, where: str = ""):
        type_name, message, where = (str(x)[:MAX_TEXT] for x in (type_name, message, where))
        super().__init__(f"{type_name}: {message}")
        self.type_name = type_name
        self.message = message
        self.where = where


def _ndarray_to_data(array: np.ndarray) -> dict:
    if array.dtype.kind not in _NUMERIC_KINDS:
        raise BridgeError(f"arrays of dtype {array.dtype} cannot cross the bridge")
    shape = list(array.shape)  # np.ascontiguousarray would turn a 0-d array into 1-d
    return {"__ndarray__": base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii"),
            "dtype": array.dtype.str, "shape": shape}


def _ndarray_from_data(data: dict) -> np.ndarray:
    dtype_name = data.get("dtype")
    if not isinstance(dtype_name, str) or not _DTYPE.fullmatch(dtype_name):
        raise BridgeError(f"refusing an array of dtype {str(dtype_name)[:40]!r}: only numeric "
                          "arrays cross the bridge")
    dtype = np.dtype(dtype_name)
    if dtype.kind not in _NUMERIC_KINDS:
        raise BridgeError(f"refusing an array of dtype {dtype}")
    shape = data.get("shape")
    if not isinstance(shape, list) or len(shape) > 32 or \
            not all(type(n) is int and 0 <= n for n in shape):
        raise BridgeError("an array's shape must be a list of non-negative integers")
    encoded = data["__ndarray__"]
    if not isinstance(encoded, str):
        raise BridgeError("an array's bytes must be base64 text")
    raw = base64.b64decode(encoded, validate=True)
    if len(raw) != math.prod(shape) * dtype.itemsize:
        raise BridgeError("an array's bytes do not match its shape")
    return np.frombuffer(raw, dtype=dtype).reshape(tuple(shape)).copy()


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
        return int(obj)
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else {"__float__": repr(float(obj))}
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
    if isinstance(obj, RemoteCallable):  # the student's own function, handed to a probe
        return {"__student__": obj._target()}
    if isinstance(obj, Portable):
        return {"__portable__": wire_name(type(obj)), "args": encode(obj.portable_args(), handles),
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
        if grader_only(obj.__module__):
            raise BridgeError(f"{obj.__module__}.{obj.__qualname__} cannot be sent to the "
                              "student's kernel, which cannot import the checks while it is "
                              "graded: define it in rlcourse.probes")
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


# --------------------------------------------------------------------------------------------
# Decoding what the kernel sends: plain data only
# --------------------------------------------------------------------------------------------


def _plain_dict(data: Any, what: str, bridge: Any, depth: int) -> dict:
    value = _decode(data, bridge, depth)
    if not isinstance(value, dict):
        raise BridgeError(f"{what} must be a dict")
    return value


def _returnable(data: dict, bridge: Any, depth: int):
    name = data["__portable__"]
    short = next((k for k, v in RETURNABLE.items() if v == name), None)
    if short is None:
        raise BridgeError(f"the kernel may not send a {str(name)[:80]!r} object; of the "
                          f"library's own types it may send: {', '.join(RETURNABLE)}")
    module_name, _, qualname = RETURNABLE[short].partition(":")
    cls = getattr(importlib.import_module(module_name), qualname)  # fixed by the table
    args = _plain_dict(data.get("args"), f"the {short}'s fields", bridge, depth)
    sync = _plain_dict(data.get("sync", {"__dict__": {}}), f"the {short}'s state", bridge, depth)
    if not all(_FIELD.fullmatch(k) for k in (*args, *sync)):
        raise BridgeError(f"a {short} sent with a field name that is not a plain identifier")
    try:
        obj = cls(**args)
    except Exception as exc:  # wrong fields: the student's object is not a valid one
        raise BridgeError(f"a {short} with fields {sorted(args)} could not be rebuilt: "
                          f"{type(exc).__name__}: {str(exc)[:300]}") from None
    for key, value in sync.items():
        if key in cls.sync:
            setattr(obj, key, value)
    return obj


def _decode(data: Any, bridge: Any, depth: int) -> Any:
    if depth > _MAX_DEPTH:
        raise BridgeError(f"bridge data nested deeper than {_MAX_DEPTH} levels")
    depth += 1
    if data is None or isinstance(data, (bool, int, float, str)):
        return data
    if isinstance(data, list):
        return [_decode(x, bridge, depth) for x in data]
    if not isinstance(data, dict):
        raise BridgeError(f"unexpected {type(data).__name__} in bridge data")
    if "__float__" in data:
        if data["__float__"] not in ("nan", "inf", "-inf"):
            raise BridgeError("a non-finite float must be 'nan', 'inf' or '-inf'")
        return float(data["__float__"])
    if "__ndarray__" in data:
        return _ndarray_from_data(data)
    if "__npscalar__" in data:
        return _ndarray_from_data(data["__npscalar__"])[()]
    if "__tuple__" in data:
        if not isinstance(data["__tuple__"], list):
            raise BridgeError("a tuple must be a list of items")
        return tuple(_decode(x, bridge, depth) for x in data["__tuple__"])
    if "__dict__" in data:
        items = data["__dict__"]
        if not isinstance(items, dict):
            raise BridgeError("a dict must be a JSON object")
        return {str(k): _decode(v, bridge, depth) for k, v in items.items()}
    if "__record__" in data:
        type_name = str(data["__record__"])[:80]
        fields = _plain_dict(data.get("fields"), f"the {type_name}'s fields", bridge, depth)
        bad = [k for k in fields if not _FIELD.fullmatch(k)]
        if bad:
            raise BridgeError(f"a {type_name} with field names that are not plain identifiers: "
                              f"{', '.join(repr(k[:40]) for k in bad[:5])}")
        return Record(type_name, fields)
    if "__tensor__" in data:
        import torch

        array = _ndarray_from_data(data["__tensor__"])
        try:
            tensor = torch.from_numpy(array)
        except TypeError as exc:
            raise BridgeError(f"a tensor of an unsupported dtype: {exc}") from None
        return tensor.requires_grad_(True) if data.get("requires_grad") is True and \
            tensor.is_floating_point() else tensor
    if "__torch_generator__" in data:
        import torch

        state = _ndarray_from_data(data["__torch_generator__"])
        if state.dtype != np.uint8 or state.ndim != 1:
            raise BridgeError("a torch generator's state must be a 1-d uint8 array")
        generator = torch.Generator()
        try:
            generator.set_state(torch.from_numpy(state))
        except RuntimeError as exc:
            raise BridgeError(f"not a torch generator's state: {str(exc)[:200]}") from None
        return generator
    if "__torch_dtype__" in data:
        import torch

        name = str(data["__torch_dtype__"]).removeprefix("torch.")
        if name not in _TORCH_DTYPES:
            raise BridgeError(f"not a torch dtype the bridge accepts: {name[:40]!r}")
        return getattr(torch, name)  # one of the fixed names above
    if "__generator__" in data:
        state = _decode(data["__generator__"], bridge, depth)
        if not isinstance(state, dict) or state.get("bit_generator") not in _BIT_GENERATORS:
            raise BridgeError("a generator's state must name one of numpy's bit generators: "
                              + ", ".join(_BIT_GENERATORS))
        bit_generator = getattr(np.random, state["bit_generator"])()  # a fixed name
        try:
            bit_generator.state = state
        except (TypeError, ValueError, KeyError) as exc:
            raise BridgeError(f"not a {state['bit_generator']} state: {str(exc)[:200]}") from None
        return np.random.Generator(bit_generator)
    if "__portable__" in data:
        return _returnable(data, bridge, depth)
    if "__handle__" in data:
        if type(data["__handle__"]) is not int:
            raise BridgeError("a handle must be an integer")
        return RemoteObject(bridge, data["__handle__"])
    for tag, what in (("__env__", "envs"), ("__function__", "functions"),
                      ("__student__", "functions")):
        if tag in data:
            raise BridgeError(f"the kernel may not send {what} to the grader: "
                              "only plain data travels that way")
    raise BridgeError(f"unknown bridge data with keys {sorted(str(k)[:40] for k in data)[:8]}")


def decode(data: Any, bridge: Any = None) -> Any:
    """Decode what the kernel sent, in the grader: plain data only (see the module's docs).

    Args:
        data: JSON-able data.
        bridge: where a handle points, to make :class:`RemoteObject` proxies.

    Raises:
        BridgeError: for anything but plain data, allow-listed records and handles.
    """
    try:
        return _decode(data, bridge, 0)
    except BridgeError:
        raise
    except (ValueError, TypeError, KeyError, RecursionError, OverflowError,
            base64.binascii.Error) as exc:
        raise BridgeError(f"malformed bridge data: {type(exc).__name__}: {str(exc)[:200]}") \
            from None


# --------------------------------------------------------------------------------------------
# Decoding what the grader sends, in the kernel: envs, helpers and handles too
# --------------------------------------------------------------------------------------------


def _resolve(name: str):
    """A function or Portable class of the ``rlcourse`` package, by ``"module:qualname"``.

    Only ever called in the student's kernel, on names the grader sent."""
    module_name, _, qualname = name.partition(":")
    if not module_name.startswith("rlcourse.") and module_name != "rlcourse":
        raise BridgeError(f"refusing to import {name!r}: only rlcourse objects cross the bridge")
    known = registered(name)
    if known is not None:
        return known
    obj = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def decode_request(data: Any, handles: dict[int, Any], namespace: dict | None = None) -> Any:
    """Decode what the grader sent, in the kernel: plain data, and also envs, the checks'
    Portable helpers, library functions, handles to objects this kernel holds, and the
    student's own functions by their name in ``namespace``."""
    if isinstance(data, list):
        return [decode_request(x, handles, namespace) for x in data]
    if not isinstance(data, dict):
        return _decode(data, None, 0)
    if "__tuple__" in data:
        return tuple(decode_request(x, handles, namespace) for x in data["__tuple__"])
    if "__dict__" in data:
        return {str(k): decode_request(v, handles, namespace)
                for k, v in data["__dict__"].items()}
    if "__student__" in data:
        return _target(data["__student__"], handles, namespace or {})
    if "__env__" in data:
        import gymnasium as gym

        return gym.make(gym.envs.registration.EnvSpec.from_json(data["__env__"]))
    if "__portable__" in data:
        cls = _resolve(str(data["__portable__"]))
        if not (isinstance(cls, type) and issubclass(cls, Portable)):
            raise BridgeError(f"{data['__portable__']} is not a portable class")
        obj = cls(**decode_request(data["args"], handles, namespace))
        for key, value in decode_request(data["sync"], handles, namespace).items():
            setattr(obj, key, value)
        return obj
    if "__function__" in data:
        return _resolve(str(data["__function__"]))
    if "__handle__" in data:
        if data["__handle__"] not in handles:
            raise BridgeError("a handle to an object that no longer exists")
        return handles[data["__handle__"]]
    if "__record__" in data:
        return Record(str(data["__record__"]),
                      decode_request(data.get("fields"), handles, namespace))
    return _decode(data, None, 0)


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
        args = decode_request(request.get("args", []), _KERNEL_HANDLES, namespace)
        kwargs = decode_request(request.get("kwargs", {"__dict__": {}}), _KERNEL_HANDLES,
                                namespace)
        fn = _target(request["target"], _KERNEL_HANDLES, namespace)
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
            "type": type(exc).__name__, "message": str(exc)[:MAX_TEXT], "where": _where(exc)}}


def _target(target: dict, handles: dict[int, Any], namespace: dict) -> Callable:
    """What a request calls: a name in the notebook, a method of an object the kernel holds,
    or a method of a probe (a :class:`Portable` of the library that runs student code here)."""
    if "probe" in target:
        probe = decode_request(target["probe"], handles, namespace)
        if not isinstance(probe, Portable):
            raise BridgeError("a probe must be a Portable object of the library")
        return getattr(probe, str(target["method"]))
    if "handle" in target:
        owner = handles.get(int(target["handle"]))
        if owner is None:
            raise BridgeError("a handle to an object that no longer exists")
        return getattr(owner, str(target["method"]))
    name = str(target["name"])
    if name not in namespace:
        raise NameError(f"name {name!r} is not defined")
    return namespace[name]


def _gradient(cls: Callable, params: tuple, request: dict) -> tuple:
    """Gradients of ``sum(cls(*params).<method>(*method_args))`` with respect to ``params``."""
    import torch

    leaves = [torch.as_tensor(p).detach().clone().requires_grad_(True) for p in params]
    method_args = decode_request(request.get("method_args", []), _KERNEL_HANDLES)
    extra_args = decode_request(request.get("extra_args", []), _KERNEL_HANDLES)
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
                 method: str | None = None, probe: Portable | None = None):
        self.bridge, self.name, self.handle, self.method = bridge, name, handle, method
        self.probe = probe

    def _target(self) -> dict:
        if self.probe is not None:
            return {"probe": encode(self.probe), "method": self.method}
        if self.handle is not None:
            return {"handle": self.handle, "method": self.method}
        return {"name": self.name}

    def __call__(self, *args, **kwargs):
        """Call it in the kernel; the answer comes back decoded as plain data."""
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
        """The kernel's id for the object."""
        return self._handle

    def __getattr__(self, name: str) -> RemoteCallable:
        if name.startswith("_"):
            raise AttributeError(name)
        return RemoteCallable(self._bridge, handle=self._handle, method=name)


class RemoteProbe:
    """A probe that runs in the kernel: a :class:`Portable` of the library that calls the
    student's functions there, many times or in an order it records, and returns plain data.

    The probe travels as its class name and constructor arguments, the student's functions
    among them by name; its methods are called in the kernel, and only their answers come
    back, decoded as plain data like any other answer.
    """

    def __init__(self, bridge: Any, probe: Portable):
        self._bridge, self._probe = bridge, probe

    def __getattr__(self, name: str) -> RemoteCallable:
        if name.startswith("_"):
            raise AttributeError(name)
        return RemoteCallable(self._bridge, method=name, probe=self._probe)


def bridge_of(value: Any) -> Any:
    """The bridge of the first remote function or object inside ``value`` (a Portable's
    arguments, lists, tuples, dicts), or None when everything in it is local."""
    if isinstance(value, RemoteCallable):
        return value.bridge
    if isinstance(value, RemoteObject):
        return value._bridge
    if isinstance(value, Portable):
        return bridge_of(value.portable_args())
    items = value.values() if isinstance(value, dict) else value \
        if isinstance(value, (list, tuple)) else ()
    for item in items:
        found = bridge_of(item)
        if found is not None:
            return found
    return None


def in_kernel(probe: Portable) -> Any:
    """``probe`` itself in a notebook; under the grader, a :class:`RemoteProbe` whose methods
    run in the student's kernel, next to the student functions it holds."""
    bridge = bridge_of(probe)
    return probe if bridge is None else RemoteProbe(bridge, probe)


class BridgeBase:
    """Encodes a request, hands it to :meth:`send`, and decodes the answer."""

    def send(self, request: dict) -> dict:
        raise NotImplementedError

    def request(self, request: dict, args: tuple, kwargs: dict):
        request = {**request, "args": encode(tuple(args)), "kwargs": encode(dict(kwargs))}
        response = self.send(request)
        if not isinstance(response, dict) or "ok" not in response:
            raise BridgeError("the kernel sent no well-formed answer")
        if response["ok"] is not True:
            error = response.get("error")
            error = error if isinstance(error, dict) else {}
            raise StudentError(str(error.get("type", "Error")), str(error.get("message", "")),
                               str(error.get("where", "")))
        portables: list = []
        _portables((tuple(args), dict(kwargs)), portables)
        states = response.get("sync", [])
        for obj, state in zip(portables, states if isinstance(states, list) else [], strict=False):
            values = decode(state) if isinstance(state, dict) else {}
            for key, value in (values.items() if isinstance(values, dict) else ()):
                if key in obj.sync:
                    setattr(obj, key, value)
        return decode(response.get("value"), bridge=self)

    def function(self, name: str) -> RemoteCallable:
        return RemoteCallable(self, name=name)


class LoopbackBridge(BridgeBase):
    """A bridge whose "kernel" is a namespace in this process, through the same JSON codec.

    Tests use it to run every check exactly as the grader would, without a kernel.
    """

    def __init__(self, namespace: dict):
        self.namespace = namespace

    def send(self, request: dict) -> dict:
        """Answer ``request`` in this process, through JSON both ways, as a kernel would."""
        wire = json.loads(json.dumps(request))
        reply = json.dumps(handle_request(wire, self.namespace))
        if len(reply) > MAX_REPLY_BYTES:
            raise BridgeError(reply_too_large(len(reply)))
        return json.loads(reply)


def reply_too_large(n_bytes: int) -> str:
    """The message for an answer over :data:`MAX_REPLY_BYTES`."""
    return (f"the answer is {n_bytes / 2**20:.1f} MB, over the {MAX_REPLY_BYTES / 2**20:g} MB "
            "the grader reads from one call; return only what the exercise asks for")
