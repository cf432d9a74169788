"""Cache keys: canonical, stable across processes, golden, and changed by any single-field edit."""
import subprocess
import sys

import numpy as np
import pytest
from pydantic import BaseModel

from pipeline.keys import array_digest, canonical_json, key_of

SAMPLE = {"stage": "knn", "version": 3, "params": {"k": 700, "block": 4096, "sigma": 0.06},
          "deps": {"source": {"bunny100k": "ab" * 32}}, "inputs": {"bunny100k.xyz": "cd" * 32}, "shape": "bunny100k",
          "extra": None}
# Computed once from SAMPLE and committed: if this changes, every user's cache would silently be invalidated.
GOLDEN = "4de71011dff85ec9fcea2314293b7412015c3181761b38f660d276f9650f54b6"


def test_canonical_json_is_sorted_and_compact():
    assert canonical_json({"b": 1, "a": [1.5, None, True]}) == '{"a":[1.5,null,true],"b":1}'


def test_key_is_stable_under_reordering():
    reordered = dict(reversed(list(SAMPLE.items())))
    reordered["params"] = dict(reversed(list(SAMPLE["params"].items())))
    assert key_of(reordered) == key_of(SAMPLE)


def test_key_equals_committed_golden_digest():
    assert key_of(SAMPLE) == GOLDEN


def test_key_is_the_same_in_a_fresh_interpreter():
    code = f"from pipeline.keys import key_of; print(key_of({SAMPLE!r}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONHASHSEED": "123", "PATH": ""}, cwd=".").stdout.strip()
    assert out == key_of(SAMPLE)


@pytest.mark.parametrize("path,value", [(("version",), 4), (("params", "k"), 701), (("params", "sigma"), 0.05),
                                        (("deps", "source", "bunny100k"), "ef" * 32), (("shape",), "bunny"),
                                        (("inputs", "bunny100k.xyz"), "00" * 32), (("extra",), {})])
def test_any_single_field_edit_changes_the_key(path, value):
    import copy

    edited = copy.deepcopy(SAMPLE)
    node = edited
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    assert key_of(edited) != key_of(SAMPLE)


def test_types_that_look_alike_key_differently():
    keys = {key_of(v) for v in (1, 1.0, "1", True, [1], None)}
    assert len(keys) == 6


def test_numpy_scalars_key_as_their_python_value_and_arrays_by_dtype_shape_bytes():
    assert key_of({"k": np.int64(7)}) == key_of({"k": 7})
    a = np.arange(6, dtype=np.int32)
    assert key_of(a) != key_of(a.astype(np.int64)) and key_of(a) != key_of(a.reshape(2, 3))
    assert array_digest(a) == array_digest(a.copy())


def test_pydantic_models_key_by_their_fields():
    class P(BaseModel):
        k: int = 3

    assert key_of(P()) == key_of({"k": 3})


def test_unknown_types_and_nan_are_refused():
    with pytest.raises(TypeError, match="cannot key a value of type object"):
        key_of({"x": object()})
    with pytest.raises(ValueError, match="non-finite"):
        key_of({"x": float("nan")})
    with pytest.raises(TypeError, match="non-str key"):
        key_of({1: 2})
