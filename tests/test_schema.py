import numpy as np
import pytest
import scipy.sparse as sp

from bmmplace import schema
from bmmplace.errors import ArtifactError


def _prov(x=1):
    return schema.Provenance(config={"x": x}, inputs={"up.h5": "k"})


def test_write_and_open_roundtrip(tmp_path):
    path = tmp_path / "fim.h5"
    m = sp.random(20, 30, density=0.1, format="csr", random_state=0) > 0

    def fill(f):
        schema.write_csr(f, "fim", m)
        schema.write_strings(f, "place_ids", [str(i) for i in range(30)])
        schema.write_ragged(f, "rag", [np.ones((2, 3)), np.zeros((0, 3)), np.arange(6).reshape(2, 3)], 3, np.float32)

    key = schema.write_artifact(path, "fim", _prov(), fill)
    with schema.open_artifact(path, "fim") as f:
        assert f.attrs["cache_key"] == key
        assert f.attrs["schema_version"] == schema.SCHEMA_VERSION
        for attr in ("bmmplace_version", "config_json", "config_sha256", "inputs_json", "created", "libraries_json"):
            assert attr in f.attrs
        assert (schema.read_csr(f, "fim", bool) != m).nnz == 0
        assert schema.read_strings(f, "place_ids")[-1] == "29"
        rag = schema.read_ragged(f, "rag")
        assert [len(r) for r in rag] == [2, 0, 2] and rag[2][1, 2] == 5
    assert key == _prov().key("fim") and key != _prov(2).key("fim")


def test_exception_while_writing_keeps_previous_artifact(tmp_path):
    path = tmp_path / "fim.h5"
    schema.write_artifact(path, "fim", _prov(1), lambda f: f.create_dataset("v", data=[1]))
    before = path.read_bytes()

    def broken(f):
        f.create_dataset("v", data=np.arange(1000))
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        schema.write_artifact(path, "fim", _prov(2), broken)
    assert path.read_bytes() == before
    assert not (tmp_path / "fim.h5.tmp").exists()
    with schema.open_artifact(path, "fim") as f:
        assert list(f["v"][()]) == [1]


def test_reader_refuses_wrong_kind_and_unknown_version(tmp_path):
    path = tmp_path / "model.h5"
    schema.write_artifact(path, "model", _prov(), lambda f: None)
    with pytest.raises(ArtifactError, match="is a model artifact, expected fim.*bmmplace build-fim"):
        schema.open_artifact(path, "fim")
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = schema.SCHEMA_VERSION + 1
    with pytest.raises(ArtifactError, match="newer than this bmmplace knows"):
        schema.open_artifact(path, "model")
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 0
    with pytest.raises(ArtifactError, match="stale.*redo the train-em stage") as exc:
        schema.open_artifact(path, "model")
    assert exc.value.format(cli=True).endswith("(rerun `bmmplace train-em` with --force)")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(ArtifactError, match="not a readable HDF5 file"):
        schema.open_artifact(tmp_path / "junk.h5", "model")
    with pytest.raises(ArtifactError, match="not found"):
        schema.open_artifact(tmp_path / "missing.h5", "model")
