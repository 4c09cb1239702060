"""Every lab's checks run through the grader's data-only bridge, or the grader refuses the lab.

The codec itself: what crosses, and what is refused.
"""

from __future__ import annotations

import importlib
import json

import numpy as np
import pytest
import torch

from rlcourse.bridge import BridgeError, LoopbackBridge, decode, encode
from rlcourse.checks import run_check
from rlcourse.grading.engine import _nbgrader, _source, grade_notebook, parse_checks
from tests.conftest import LABS, load_notebook, solution_path


def graded_checks(lab: str):
    for cell in load_notebook(solution_path(lab))["cells"]:
        if _nbgrader(cell).get("grade"):
            yield from parse_checks(_source(cell))


@pytest.mark.parametrize("lab", LABS)
def test_the_reference_passes_every_check_through_the_bridge_or_the_grader_refuses(lab):
    checks = importlib.import_module(f"rlcourse.checks.{lab.split('_')[0]}")
    if not getattr(checks, "BRIDGE_READY", True):
        with pytest.raises(ValueError, match="cannot yet run outside the student's kernel"):
            grade_notebook(solution_path(lab), lab, "x")
        pytest.skip(f"{lab} is not bridge-ready yet; rlcourse-grade refuses it")
    namespace = dict(vars(importlib.import_module(f"rlcourse.reference.{lab}")))
    bridge = LoopbackBridge(namespace)
    for c in graded_checks(lab):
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


@pytest.mark.parametrize("data", [
    {"__ndarray__": "AAAA", "dtype": "|O", "shape": [1]},          # object arrays: refused
    {"__ndarray__": "AAAA", "dtype": "<f8", "shape": [5]},         # bytes don't match the shape
    {"__portable__": "os:system", "args": {"__dict__": {}}, "sync": {"__dict__": {}}},
    {"__function__": "builtins:eval"},
    {"__pickle__": "gASV"},
])
def test_the_codec_refuses_anything_that_could_run_code(data):
    with pytest.raises(BridgeError):
        decode(data)


def test_objects_that_cannot_cross_are_named():
    with pytest.raises(BridgeError, match="a object cannot cross|cannot cross the bridge"):
        encode(object())
    with pytest.raises(BridgeError, match="dtype object"):
        encode(np.array([object()]))
