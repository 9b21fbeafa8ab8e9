"""Property-based tests of the dataset stage's readers: a builder's
``dataset.json`` with any value replaced or removed, a manifest's and a
status log's bytes mutated, and a voxel-label file's members replaced, are
read or refused in one line, within the memory bound."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from perfception.dataset.index import open_dataset
from perfception.dataset.manifest import read_manifest
from perfception.dataset.status import StatusLog
from perfception.geometry.labels import read_voxel_labels, write_voxel_labels
from tests.mutations import FUZZ, mutated_bytes, mutated_json, mutated_npz, reads_or_refuses, scratch, scratch_copy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from testkit.bad_inputs import make_samples

    return make_samples(tmp_path_factory.mktemp("samples")).dataset


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_a_mutated_dataset_index_is_read_or_refused_in_one_line(dataset, data):
    index = json.loads((dataset / "dataset.json").read_text())
    with scratch_copy(dataset) as ds:
        (ds / "dataset.json").write_text(json.dumps(data.draw(mutated_json(index))))
        reads_or_refuses(lambda: [s.scene_file for s in open_dataset(ds).scenes])


@FUZZ
@given(data=st.data())
def test_a_mutated_manifest_is_read_or_refused_in_one_line(dataset, data):
    csv = f"id,path,kind,label,split\ntoy,{dataset},nerf,thing,train\nb,{dataset},nerf,other,val\n"
    jsonl = json.dumps({"id": "toy", "path": str(dataset), "kind": "nerf", "label": "thing"}) + "\n"
    suffix, text = data.draw(st.sampled_from([(".csv", csv), (".jsonl", jsonl)]))
    with scratch() as d:
        m = d / f"manifest{suffix}"
        m.write_bytes(data.draw(mutated_bytes(text.encode())))
        reads_or_refuses(lambda: read_manifest(m, check_paths=False))


@FUZZ
@given(data=st.data())
def test_a_mutated_status_log_is_read_or_refused_in_one_line(dataset, data):
    with scratch() as d:
        log = d / "status.jsonl"
        log.write_bytes(data.draw(mutated_bytes((dataset / "status.jsonl").read_bytes())))
        reads_or_refuses(lambda: StatusLog(log).latest())


@FUZZ
@given(data=st.data())
def test_a_mutated_voxel_label_file_is_read_or_refused_in_one_line(tmp_path_factory, data):
    with scratch() as d:
        src = d / "labels.npz"
        write_voxel_labels(src, np.arange(10) % 3, np.zeros(10, np.float32), ("a", "b", "c"), 0.05, "test")
        src.write_bytes(data.draw(mutated_npz(src)))
        reads_or_refuses(lambda: read_voxel_labels(src, 10))
