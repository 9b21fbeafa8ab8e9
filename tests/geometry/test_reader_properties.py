"""Property-based tests of the geometry stage's readers: a capture's
``transforms.json`` with any value replaced or removed (or its bytes
mutated), and a labelled PLY with its header's counts and types or its
bytes mutated, are read or refused in one line, within the memory bound."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from perfception.geometry.ply import read_ply, write_ply
from perfception.geometry.readers import open_scene
from tests.mutations import FUZZ, mutated_bytes, mutated_json, reads_or_refuses, scratch, scratch_copy


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from perfception.geometry.synthetic import ObjectConfig, generate_object

    return generate_object(
        tmp_path_factory.mktemp("cap") / "object", ObjectConfig(seed=2), views=4, width=16, height=16
    )


@pytest.fixture(scope="module")
def ply_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("ply") / "labels.ply"
    pts = np.random.default_rng(0).random((20, 3))
    write_ply(
        p,
        pts,
        (pts * 255).astype(np.uint8),
        {"label": np.arange(20, dtype=np.uint16)},
        np.array([[0, 1, 2], [2, 3, 4]]),
    )
    return p.read_bytes()


def _read_capture(cap):
    scene = open_scene(cap)
    for i in range(len(scene)):
        scene[i]


@FUZZ
@given(data=st.data())
def test_a_mutated_transforms_json_is_read_or_refused_in_one_line(capture, data):
    meta = json.loads((capture / "transforms.json").read_text())
    with scratch_copy(capture) as cap:
        if data.draw(st.booleans()):
            (cap / "transforms.json").write_text(json.dumps(data.draw(mutated_json(meta))))
        else:
            raw = (cap / "transforms.json").read_bytes()
            (cap / "transforms.json").write_bytes(data.draw(mutated_bytes(raw)))
        reads_or_refuses(lambda: _read_capture(cap))


@st.composite
def mutated_header(draw, data: bytes) -> bytes:
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    i = draw(st.sampled_from([k for k, ln in enumerate(lines) if ln.startswith(("element", "property", "format"))]))
    words = lines[i].split()
    if words[0] == "element":
        words[2] = str(draw(st.integers(0, 10**15)))
    elif words[0] == "property":
        words[-2 if words[1] != "list" else 2] = draw(
            st.sampled_from(["uchar", "int", "double", "float", "list", "bogus"])
        )
    else:
        words[1] = draw(st.sampled_from(["ascii", "binary_big_endian", "binary_little_endian", "utf8"]))
    lines[i] = " ".join(words)
    return ("\n".join(lines) + "\n").encode() + b"end_header\n" + body


@FUZZ
@given(data=st.data())
def test_a_mutated_ply_is_read_or_refused_in_one_line(ply_bytes, data):
    raw = data.draw(mutated_header(ply_bytes) if data.draw(st.booleans()) else mutated_bytes(ply_bytes))
    with scratch() as d:
        (d / "labels.ply").write_bytes(raw)
        reads_or_refuses(lambda: read_ply(d / "labels.ply"))


@pytest.fixture(scope="module")
def sens_bytes(tmp_path_factory):
    from perfception.geometry.readers import sens

    p = tmp_path_factory.mktemp("sens") / "scan.sens"
    rng = np.random.default_rng(1)
    k = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    sens.write(
        p, [rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)] * 2, [np.full((12, 16), 1.5)] * 2, [np.eye(4)] * 2, k, k
    )
    return p.read_bytes()


@FUZZ
@given(data=st.data())
def test_a_mutated_sens_file_is_read_or_refused_in_one_line(sens_bytes, data):
    from perfception.geometry.readers import sens

    raw = data.draw(mutated_bytes(sens_bytes))
    with scratch() as d:
        (d / "scan.sens").write_bytes(raw)

        def read():
            scene = sens.read(d / "scan.sens")
            for i in range(len(scene)):
                scene[i]

        reads_or_refuses(read)
