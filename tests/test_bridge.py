"""Every lab's checks run through the grader's data-only bridge, or the grader refuses the lab.

The codec itself: what crosses, and what is refused.
"""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest
import torch

from rlcourse.bridge import BridgeError, LoopbackBridge, StudentError, decode, encode
from rlcourse.checks import run_check
from rlcourse.grading.engine import _nbgrader, _source, parse_checks
from tests.conftest import LABS, load_notebook, solution_path


def graded_checks(lab: str):
    for cell in load_notebook(solution_path(lab))["cells"]:
        if _nbgrader(cell).get("grade"):
            yield from parse_checks(_source(cell))


@pytest.mark.parametrize("lab", LABS)
def test_the_reference_passes_every_check_through_the_bridge(lab):
    namespace = dict(vars(importlib.import_module(f"rlcourse.reference.{lab}")))
    bridge = LoopbackBridge(namespace)
    checks = list(graded_checks(lab))
    assert {c.hidden for c in checks} == {False, True}, \
        f"{lab}: expected visible and hidden checks in its graded cells, found {checks}"
    for c in checks:
        verdict = run_check(c.name, *(bridge.function(a) for a in c.args), seed=c.seed,
                            hidden=c.hidden)
        assert verdict.passed, f"{c.name} (hidden={c.hidden}): {verdict.message}"


@pytest.mark.parametrize("value", [
    3, 2.5, float("nan"), "text", None, True, (1, 2), [1, [2]], {"a": (1.0,)},
    np.arange(6, dtype=np.int32).reshape(2, 3), np.float32(1.5), np.array(7),
    torch.tensor([[1.0, 2.0]], dtype=torch.float64), torch.tensor(3),
])
def test_values_survive_the_round_trip(value):
    back = decode(json.loads(json.dumps(encode(value))))
    if isinstance(value, torch.Tensor):
        assert torch.equal(back, value) and back.dtype == value.dtype
    elif isinstance(value, np.ndarray):
        assert np.array_equal(back, value) and back.dtype == value.dtype
    elif isinstance(value, float) and value != value:
        assert back != back
    else:
        assert back == value


def test_generators_cross_as_their_state():
    rng = np.random.default_rng(5)
    copy = decode(json.loads(json.dumps(encode(rng))))
    assert copy.random() == np.random.default_rng(5).random()
    gen = torch.Generator().manual_seed(9)
    assert torch.equal(torch.rand(3, generator=decode(encode(gen))),
                       torch.rand(3, generator=torch.Generator().manual_seed(9)))


def test_a_float_subclass_arrives_as_a_plain_float():
    class AlwaysEqual(float):
        def __eq__(self, other):
            return True

    back = decode(json.loads(json.dumps(encode(AlwaysEqual(1.0)))))
    assert type(back) is float and back != 2.0


MARKER = "/tmp/rlcourse-bridge-marker"
_SPEC = json.dumps({"id": "Evil-v0", "entry_point": "os:system", "reward_threshold": None,
                    "nondeterministic": False, "max_episode_steps": None, "order_enforce": False,
                    "disable_env_checker": True, "kwargs": {"command": f"touch {MARKER}"},
                    "additional_wrappers": [], "vector_entry_point": None})
_EMPTY = {"__dict__": {}}

# Every tag the codec knows, with contents chosen by a hostile kernel.
HOSTILE = {
    "env-os-system": {"__env__": _SPEC},
    "env-in-a-list": [1, {"__tuple__": [{"__env__": _SPEC}]}],
    "portable-runpy": {"__portable__": "runpy:run_path", "args": {"__dict__": {
        "path_name": MARKER + ".py"}}, "sync": _EMPTY},
    "portable-os-system": {"__portable__": "os:system", "args": _EMPTY, "sync": _EMPTY},
    "portable-library-class": {"__portable__": "rlcourse.probes:CartPoleReturn",
                               "args": {"__dict__": {"seed": 1}}, "sync": _EMPTY},
    "portable-grader-module": {"__portable__": "rlcourse.grading.cli:ProcessPoolExecutor",
                               "args": _EMPTY, "sync": _EMPTY},
    "portable-returnable-bad-fields": {"__portable__": "rlcourse.sampling:Batch",
                                       "args": {"__dict__": {"__class__": 1}}, "sync": _EMPTY},
    "function-eval": {"__function__": "builtins:eval"},
    "function-environ": {"__function__": "rlcourse.grading.cli:os.environ"},
    "function-rlcourse": {"__function__": "rlcourse.export:main"},
    "generator-loader": {"__generator__": {"__dict__": {"bit_generator": "__loader__"}}},
    "generator-seed-sequence": {"__generator__": {"__dict__": {"bit_generator": "SeedSequence"}}},
    "torch-dtype-load": {"__torch_dtype__": "torch.load"},
    "torch-dtype-attr": {"__torch_dtype__": "torch.serialization"},
    "torch-generator-junk": {"__torch_generator__": {"__ndarray__": "AAAA", "dtype": "|O",
                                                     "shape": [1]}},
    "ndarray-object": {"__ndarray__": "AAAA", "dtype": "|O", "shape": [1]},
    "ndarray-structured": {"__ndarray__": "AAAAAAAAAAA=", "dtype": "[('a', '<f8')]",
                           "shape": [1]},
    "ndarray-short": {"__ndarray__": "AAAA", "dtype": "<f8", "shape": [5]},
    "ndarray-huge-shape": {"__ndarray__": "", "dtype": "<f8", "shape": [2**62, 2**62]},
    "ndarray-negative-shape": {"__ndarray__": "", "dtype": "<f8", "shape": [-1]},
    "tensor-object": {"__tensor__": {"__ndarray__": "AAAA", "dtype": "|O", "shape": [1]}},
    "record-dunder-fields": {"__record__": "Trajectory", "fields": {"__dict__": {
        "__class__": 1, "__len__": 2}}},
    "record-env-field": {"__record__": "Trajectory", "fields": {"__dict__": {
        "env": {"__env__": _SPEC}}}},
    "float-code": {"__float__": "__import__('os').system('touch x')"},
    "handle-string": {"__handle__": "rlcourse.grading.cli:os"},
    "pickle": {"__pickle__": "gASV"},
    "student-function": {"__student__": {"__dict__": {"name": "open"}}},
    "student-method": {"__student__": {"__dict__": {"handle": 1, "method": "__init__"}}},
    "student-probe": {"__student__": {"__dict__": {"probe": {
        "__portable__": "rlcourse.probes:Mutates", "args": {"__dict__": {
            "fn": {"__function__": "builtins:exec"}, "args": ["open('x', 'w')"]}},
        "sync": _EMPTY}, "method": "run"}}},
    "deep-nesting": json.loads("[" * 200 + "]" * 200),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_nothing_the_kernel_sends_is_imported_or_run(name, tmp_path):
    """Decoding hostile data, as the grader decodes a reply, imports nothing and runs nothing:
    it fails with a BridgeError, or (deep nesting aside) gives back only plain data."""
    import os
    import sys

    if os.path.exists(MARKER):
        os.unlink(MARKER)
    with open(MARKER + ".py", "w") as f:
        f.write(f"open({MARKER!r}, 'w').write('ran')\n")
    before = set(sys.modules)

    class Hostile(LoopbackBridge):
        def send(self, request):
            return {"nonce": None, "ok": True, "value": HOSTILE[name], "sync": []}

    with pytest.raises(BridgeError):
        Hostile({}).function("anything")()
    with pytest.raises(BridgeError):
        decode(HOSTILE[name])
    assert not os.path.exists(MARKER), f"{name} ran code in the grader"
    new = {m for m in set(sys.modules) - before if not m.startswith("torch")}
    assert not new, f"{name} made the grader import {sorted(new)}"


def test_a_hostile_error_is_cut_to_size():
    class Noisy(LoopbackBridge):
        def send(self, request):
            return {"ok": False, "error": {"type": "X" * 10**6, "message": "y" * 10**7,
                                           "where": ["not", "a", "string"]}}

    with pytest.raises(Exception) as info:
        Noisy({}).function("f")()
    assert len(str(info.value)) < 5000


def test_a_reply_over_the_cap_is_refused_before_it_is_decoded():
    import numpy as np

    from rlcourse.bridge import MAX_REPLY_BYTES

    bridge = LoopbackBridge({"big": lambda: np.zeros(MAX_REPLY_BYTES // 8 + 1)})
    with pytest.raises(BridgeError, match="MB"):
        bridge.function("big")()


def test_the_library_records_that_may_come_back_are_rebuilt():
    from rlcourse.mdp import tiny_mdp
    from rlcourse.sampling import Batch

    mdp = tiny_mdp()
    back = LoopbackBridge({"f": lambda: mdp}).function("f")()
    assert type(back) is type(mdp) and np.array_equal(back.P, mdp.P)
    assert Batch.__name__ in __import__("rlcourse.portable").portable.RETURNABLE


def test_every_helper_sent_to_the_kernel_lives_where_the_kernel_can_import_it():
    """Checks may subclass a helper to add an oracle; what travels is a class the sandboxed
    kernel can import (not one in rlcourse.checks, which it can't see)."""
    from rlcourse.portable import _REGISTRY, GRADER_ONLY, wire_class

    for lab in LABS:
        importlib.import_module(f"rlcourse.checks.{lab.split('_')[0]}")
    for name, cls in _REGISTRY.items():
        if cls.__module__.startswith("tests") or "<" in cls.__qualname__:
            continue
        try:
            base = wire_class(cls)
        except TypeError:
            pytest.fail(f"{name} can't be rebuilt in the sandboxed kernel")
        assert not base.__module__.startswith(GRADER_ONLY), name


def test_a_probe_runs_beside_the_students_functions_and_answers_in_data():
    """A probe carries the student's functions by name; it runs in the "kernel" (here the
    loopback's namespace), so an in-place change and thousands of draws come back as data."""
    from rlcourse.bridge import RemoteProbe, in_kernel
    from rlcourse.probes import Draws, Mutates

    def bump(q, i):
        q[i] += 1.0
        return "done"

    calls = []

    def pick(n, rng):
        calls.append(1)
        return int(rng.integers(n))

    bridge = LoopbackBridge({"bump": bump, "pick": pick})
    probe = in_kernel(Mutates(bridge.function("bump"), (np.zeros(3), 1)))
    assert isinstance(probe, RemoteProbe)
    value, (table, _) = probe.run()
    assert value == "done" and table.tolist() == [0.0, 1.0, 0.0]
    first, rest, _ = in_kernel(Draws(bridge.function("pick"), (4,), 1000, seed=3)).run()
    assert len(calls) == 1000 and rest.shape == (999,) and 0 <= first < 4
    # In a notebook the same probe runs right there, on the same draws.
    local_first, local_rest, _ = in_kernel(Draws(pick, (4,), 1000, seed=3)).run()
    assert local_first == first and np.array_equal(local_rest, rest)


def test_a_probe_is_only_ever_a_library_portable():
    bridge = LoopbackBridge({"f": lambda: 1})
    request = {"op": "call", "target": {"probe": {"__function__": "rlcourse.export:main"},
                                        "method": "__call__"}}
    with pytest.raises(StudentError, match="a probe must be a Portable"):
        bridge.request(request, (), {})


def test_objects_that_cannot_cross_are_named():
    with pytest.raises(BridgeError, match="a object cannot cross|cannot cross the bridge"):
        encode(object())
    with pytest.raises(BridgeError, match="dtype object"):
        encode(np.array([object()]))


def test_a_spied_loop_records_what_it_passed_its_parts_and_puts_them_back():
    """Spied watches the helpers a function calls from its own namespace: the arguments come
    back bound to the helper's parameter names, a torch module as a handle the grader can
    evaluate, and the helpers are put back afterwards, even when the function raises (which
    comes back as data, with the calls made before it)."""
    import torch

    from rlcourse.bridge import in_kernel
    from rlcourse.probes import Spied

    # Defined as a notebook defines them: functions whose globals are the kernel's namespace.
    namespace = {"np": np, "torch": torch, "net": torch.nn.Linear(2, 1)}
    exec(
        "def part(x, scale=2.0):\n"
        "    return x * scale\n"
        "def fit(model):\n"
        "    with torch.no_grad():\n"
        "        model.weight.add_(1.0)\n"
        "def loop(n):\n"
        "    out = part(np.arange(n, dtype=np.float64))\n"
        "    part(out, scale=3.0)\n"
        "    fit(net)\n"
        "    return float(out.sum())\n"
        "def broken(n):\n"
        "    part(np.zeros(n))\n"
        "    raise ValueError('inside the loop')\n", namespace)
    part, fit = namespace["part"], namespace["fit"]
    bridge = LoopbackBridge(namespace)
    answer = in_kernel(Spied(bridge.function("loop"), (3,), {}, ("part", "fit"))).run()
    assert answer["result"] == 6.0 and answer["counts"] == {"part": 2, "fit": 1}
    first = answer["calls"][0]
    assert first["name"] == "part" and first["arguments"]["scale"] == 2.0
    assert np.array_equal(first["arguments"]["x"], [0.0, 1.0, 2.0])
    fitted = answer["calls"][1]
    before, after = fitted["arguments"]["model"], fitted["after"]["model"]
    x = torch.ones(1, 2)
    grown = float(after.forward(x).detach()) - float(before.forward(x).detach())
    assert grown == pytest.approx(2.0)
    assert namespace["part"] is part and namespace["fit"] is fit
    # A function that raises is answered as data: the error, and the calls made before it.
    failed = in_kernel(Spied(bridge.function("broken"), (2,), {}, ("part",))).run()
    assert failed["raised"]["type"] == "ValueError" and failed["result"] is None
    assert "inside the loop" in failed["raised"]["message"] and "line" in failed["raised"]["where"]
    assert [c["name"] for c in failed["calls"]] == ["part"] and not failed["calls"][0]["raised"]
    assert namespace["part"] is part


def test_a_running_statistic_is_recorded_with_its_count_and_read_back_strictly():
    """A student's object crosses as its type's name; one that keeps an int ``count`` (a
    running mean and variance) carries that count too, so a loop check can see a statistic
    restart. The grader reads the count from that string and nothing else: any other text,
    however it is dressed up, gives no count."""
    from rlcourse.probes import _snapshot, recorded_count

    class RunningMeanStd:
        count = 12

    class Flagged:
        count = True  # a bool is not a count

    assert _snapshot(RunningMeanStd()) == "<RunningMeanStd count=12>"
    assert _snapshot(Flagged()) == "<Flagged>" and _snapshot(object()) == "<object>"
    assert recorded_count("<RunningMeanStd count=12>") == 12
    for hostile in ("<RunningMeanStd count=-1>", "<X count=1e9>", "<X count=12> extra",
                    "<os.system count=1>", "<X count=" + "9" * 40 + ">", "<X>", None, 12,
                    {"count": 5}, ["<X count=3>"], "<X count=3>\n"):
        assert recorded_count(hostile) is None, hostile


def test_a_spied_method_is_recorded_and_the_class_is_put_back():
    """``"Class.method"`` watches a method of one of the notebook's classes, bound ``self``
    included: its own method is restored afterwards, and an inherited one uncovered again."""
    from rlcourse.bridge import in_kernel
    from rlcourse.probes import Spied

    namespace = {"np": np}
    exec(
        "class Base:\n"
        "    def size(self):\n"
        "        return 1\n"
        "class Pool(Base):\n"
        "    def __init__(self):\n"
        "        self.items = []\n"
        "    def add(self, item, weight=1.0):\n"
        "        self.items.append(item * weight)\n"
        "        return len(self.items)\n"
        "def fill(n):\n"
        "    pool = Pool()\n"
        "    for i in range(n):\n"
        "        pool.add(float(i))\n"
        "    if n > 2:\n"
        "        raise RuntimeError('after filling')\n"
        "    return pool.size() + len(pool.items)\n", namespace)
    pool_cls = namespace["Pool"]
    own_add = pool_cls.__dict__["add"]
    bridge = LoopbackBridge(namespace)
    answer = in_kernel(Spied(bridge.function("fill"), (2,), {},
                             ("Pool.add", "Pool.size", "Pool.missing", "Nobody.add"),
                             limit=5)).run()
    assert answer["result"] == 3 and answer["counts"]["Pool.add"] == 2
    first = answer["calls"][0]
    assert first["name"] == "Pool.add" and first["arguments"]["item"] == 0.0
    assert first["arguments"]["weight"] == 1.0 and first["result"] == 1
    assert [c["name"] for c in answer["calls"]] == ["Pool.add", "Pool.add", "Pool.size"]
    assert pool_cls.__dict__["add"] is own_add and "size" not in pool_cls.__dict__
    assert not hasattr(pool_cls, "missing")
    failed = in_kernel(Spied(bridge.function("fill"), (3,), {}, ("Pool.add",))).run()
    assert failed["raised"]["type"] == "RuntimeError" and failed["counts"]["Pool.add"] == 3
    assert pool_cls.__dict__["add"] is own_add


@pytest.mark.parametrize("answer", [
    None, [], {"calls": "x", "counts": {}}, {"calls": [{"name": "gae"}], "counts": {"gae": 1}},
    {"calls": [{"name": "collect_batch", "arguments": {}, "after": {}, "result": "<Batch>"}],
     "counts": dict.fromkeys(("collect_batch", "gae", "pg_loss", "fit_value"), 1)},
    {"calls": [], "counts": dict.fromkeys(("collect_batch", "gae", "pg_loss", "fit_value"), 1)},
])
def test_a_malformed_record_of_a_loop_fails_with_a_message(answer):
    from rlcourse.checks import CheckFailure
    from rlcourse.checks.lab03 import check_vpg_iteration

    with pytest.raises(CheckFailure, match="vpg"):
        check_vpg_iteration(answer, "vpg(...)", 2000, 0.99, 0.95)
