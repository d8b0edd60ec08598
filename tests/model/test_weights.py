"""safetensors I/O (incl. bf16), sharded checkpoints, config normalisation, take/flatten."""

import json
import os

import ml_dtypes
import numpy as np
import pytest

from effvla_jax import weights as W
from effvla_jax.weights import CheckpointError


def _tensors(rng):
    return {
        "model.embed_tokens.weight": rng.standard_normal((7, 5)).astype(np.float32),
        "model.layers.0.self_attn.q_proj.weight": rng.standard_normal((4, 5)).astype(ml_dtypes.bfloat16),
        "half": rng.standard_normal((3,)).astype(np.float16),
        "double": rng.standard_normal((2, 2)),
        "i64": rng.integers(-2**40, 2**40, (3,), dtype=np.int64),
        "i32": rng.integers(-9, 9, (2, 3), dtype=np.int32),
        "i8": rng.integers(-128, 127, (5,), dtype=np.int8),
        "u8": rng.integers(0, 255, (1, 1, 3), dtype=np.uint8),
        "mask": rng.random((4,)) > 0.5,
        "scalar": np.float32(3.5),
        "empty": np.zeros((0, 3), np.float32),
        "f8": rng.standard_normal((6,)).astype(ml_dtypes.float8_e4m3fn),
    }


def test_roundtrip_all_dtypes_and_layout(tmp_path):
    t = _tensors(np.random.default_rng(0))
    path = tmp_path / "m.safetensors"
    W.save_safetensors(path, t, metadata={"format": "np", "step": "3"})
    got = W.load_safetensors(path)
    assert set(got) == set(t)
    for k, v in t.items():
        assert got[k].dtype == np.asarray(v).dtype, k
        assert got[k].shape == np.asarray(v).shape, k
        assert got[k].tobytes() == np.asarray(v).tobytes(), k  # bit-exact, NaN-safe
    assert got.metadata == {"format": "np", "step": "3"}
    assert isinstance(got["i32"].base, np.memmap) or isinstance(got["i32"], np.memmap)
    assert not got["i32"].flags.writeable  # a read-only map, never a silent copy-on-write
    # Header padded to 8 bytes and every tensor aligned to its itemsize.
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert (8 + n) % 8 == 0
    header = json.loads(raw[8:8 + n])
    for k, info in header.items():
        if k != "__metadata__":
            assert (8 + n + info["data_offsets"][0]) % got[k].dtype.itemsize == 0, k
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def test_bf16_bytes_are_the_top_half_of_float32(tmp_path):
    x = np.array([1.0, -2.5, 3.140625, 1e-3, 65280.0], np.float32)
    W.save_safetensors(tmp_path / "b.safetensors", {"x": x.astype(ml_dtypes.bfloat16)})
    raw = (tmp_path / "b.safetensors").read_bytes()
    n = int.from_bytes(raw[:8], "little")
    assert json.loads(raw[8:8 + n])["x"]["dtype"] == "BF16"
    stored = np.frombuffer(raw[8 + n:], "<u2")
    expected = (x.astype(ml_dtypes.bfloat16).astype(np.float32).view("<u4") >> 16).astype("<u2")
    np.testing.assert_array_equal(stored, expected)
    np.testing.assert_array_equal(W.load_safetensors(tmp_path / "b.safetensors")["x"].astype(np.float32),
                                  x.astype(ml_dtypes.bfloat16).astype(np.float32))


def test_interop_with_reference_safetensors(tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    t = {k: v for k, v in _tensors(np.random.default_rng(1)).items()
         if np.asarray(v).dtype not in (np.dtype(ml_dtypes.bfloat16), np.dtype(ml_dtypes.float8_e4m3fn))}
    W.save_safetensors(tmp_path / "ours.safetensors", t, metadata={"a": "b"})
    theirs = st.load_file(str(tmp_path / "ours.safetensors"))
    assert set(theirs) == set(t)
    for k in t:
        np.testing.assert_array_equal(theirs[k], t[k], err_msg=k)
    st.save_file({k: np.asarray(v) for k, v in t.items()}, str(tmp_path / "theirs.safetensors"),
                 metadata={"c": "d"})
    ours = W.load_safetensors(tmp_path / "theirs.safetensors")
    assert ours.metadata == {"c": "d"}
    for k in t:
        assert ours[k].dtype == np.asarray(t[k]).dtype
        np.testing.assert_array_equal(ours[k], t[k], err_msg=k)


def test_save_is_atomic_and_validates(tmp_path):
    path = tmp_path / "m.safetensors"
    W.save_safetensors(path, {"a": np.ones(3, np.float32)})
    before = path.read_bytes()
    with pytest.raises(CheckpointError, match="'bad'.*unsupported dtype"):
        W.save_safetensors(path, {"a": np.ones(3), "bad": np.array(["x"])})
    with pytest.raises(CheckpointError, match="metadata"):
        W.save_safetensors(path, {"a": np.ones(3)}, metadata={"k": 1})
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.safetensors"]


def _write(path, header_bytes, data=b""):
    path.write_bytes(len(header_bytes).to_bytes(8, "little") + header_bytes + data)
    return path


def test_corrupt_files_name_the_file(tmp_path):
    good = tmp_path / "good.safetensors"
    W.save_safetensors(good, {"w": np.arange(16, dtype=np.float32)})
    raw = good.read_bytes()
    cases = {
        "truncated": (raw[:-10], "truncated"),
        "short": (raw[:5], "too short"),
        "hugeheader": ((10**9).to_bytes(8, "little") + raw[8:], "header length"),
        "notjson": (None, "not valid JSON"),
    }
    for name, (content, msg) in cases.items():
        p = tmp_path / f"{name}.safetensors"
        if content is None:
            _write(p, b"{not json")
        else:
            p.write_bytes(content)
        with pytest.raises(CheckpointError, match=msg) as e:
            W.load_safetensors(p)
        assert str(p) in str(e.value)
    p = _write(tmp_path / "size.safetensors",
               json.dumps({"w": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}}).encode(), b"\0" * 8)
    with pytest.raises(CheckpointError, match="'w'.*needs 12"):
        W.load_safetensors(p)
    p = _write(tmp_path / "dtype.safetensors",
               json.dumps({"w": {"dtype": "C64", "shape": [1], "data_offsets": [0, 8]}}).encode(), b"\0" * 8)
    with pytest.raises(CheckpointError, match="'w'.*unsupported dtype"):
        W.load_safetensors(p)
    p = _write(tmp_path / "overlap.safetensors", json.dumps({
        "a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
        "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}}).encode(), b"\0" * 12)
    with pytest.raises(CheckpointError, match="overlap"):
        W.load_safetensors(p)
    with pytest.raises(CheckpointError, match="nope.safetensors"):
        W.load_safetensors(tmp_path / "nope.safetensors")


def _shard(tmp_path, rng):
    a = {"model.norm.weight": rng.standard_normal(4).astype(np.float32),
         "model.layers.0.mlp.up_proj.weight": rng.standard_normal((6, 4)).astype(ml_dtypes.bfloat16)}
    b = {"lm_head.weight": rng.standard_normal((9, 4)).astype(np.float32)}
    W.save_safetensors(tmp_path / "model-00001-of-00002.safetensors", a)
    W.save_safetensors(tmp_path / "model-00002-of-00002.safetensors", b)
    wm = {k: "model-00001-of-00002.safetensors" for k in a} | {k: "model-00002-of-00002.safetensors" for k in b}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": wm}))
    return a | b


def test_sharded_checkpoint(tmp_path):
    ref = _shard(tmp_path, np.random.default_rng(2))
    for src in (tmp_path, tmp_path / "model.safetensors.index.json"):
        got = W.load_checkpoint(src)
        assert set(got) == set(ref)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k])
        assert got.files["lm_head.weight"].endswith("model-00002-of-00002.safetensors")
    # The shard-file error names the shard and a key it should hold.
    os.remove(tmp_path / "model-00002-of-00002.safetensors")
    with pytest.raises(CheckpointError, match=r"model-00002-of-00002.*lm_head\.weight"):
        W.load_checkpoint(tmp_path)


def test_index_pointing_at_wrong_shard(tmp_path):
    _shard(tmp_path, np.random.default_rng(3))
    idx = json.loads((tmp_path / "model.safetensors.index.json").read_text())
    idx["weight_map"]["model.extra.weight"] = "model-00002-of-00002.safetensors"
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(idx))
    with pytest.raises(CheckpointError, match="model.extra.weight"):
        W.load_checkpoint(tmp_path)


def test_single_file_dir_and_empty_dir(tmp_path):
    W.save_safetensors(tmp_path / "model.safetensors", {"x": np.ones((2, 2), np.int32)})
    assert W.load_checkpoint(tmp_path)["x"].sum() == 4
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="empty.*no model.safetensors"):
        W.load_checkpoint(tmp_path / "empty")


def test_read_config_both_formats(tmp_path):
    hub = {"model_type": "qwen2", "rope_theta": 1000000.0, "torch_dtype": "bfloat16",
           "hidden_size": 64}
    tf5 = {"model_type": "qwen2", "rope_parameters": {"rope_theta": 1000000.0, "rope_type": "default"},
           "dtype": "bfloat16", "hidden_size": 64}
    nested = {"text_config": dict(tf5, rope_parameters={"rope_theta": 5e5, "rope_type": "default"}),
              "vision_config": {"dtype": "float32", "hidden_size": 32}}
    (tmp_path / "hub.json").write_text(json.dumps(hub))
    (tmp_path / "tf5.json").write_text(json.dumps(tf5))
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "config.json").write_text(json.dumps(nested))
    a, b = W.read_config(tmp_path / "hub.json"), W.read_config(tmp_path / "tf5.json")
    for c in (a, b):
        assert c["rope_theta"] == 1e6 and c["torch_dtype"] == "bfloat16" and c["hidden_size"] == 64
    n = W.read_config(tmp_path / "d")
    assert n["text_config"]["rope_theta"] == 5e5 and n["text_config"]["torch_dtype"] == "bfloat16"
    assert n["vision_config"]["torch_dtype"] == "float32"
    scaled = dict(tf5, rope_parameters={"rope_theta": 1e6, "rope_type": "yarn", "factor": 4.0})
    (tmp_path / "y.json").write_text(json.dumps(scaled))
    assert W.read_config(tmp_path / "y.json")["rope_scaling"] == {"rope_type": "yarn", "factor": 4.0}
    (tmp_path / "bad.json").write_text(json.dumps(dict(tf5, rope_theta=1e4)))
    with pytest.raises(CheckpointError, match="rope_theta"):
        W.read_config(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(CheckpointError, match="broken.json"):
        W.read_config(tmp_path / "broken.json")
    with pytest.raises(CheckpointError, match="missing.*cannot read"):
        W.read_config(tmp_path / "d" / "missing")


def test_take(tmp_path):
    rng = np.random.default_rng(4)
    w = rng.standard_normal((6, 4)).astype(np.float32)
    W.save_safetensors(tmp_path / "model.safetensors", {"vision_model.encoder.fc.weight": w})
    flat = W.load_checkpoint(tmp_path)
    got = W.take(flat, "encoder.fc.weight", (4, 6), transpose=True, prefixes=("", "vision_model."))
    np.testing.assert_array_equal(got, w.T)
    with pytest.raises(CheckpointError) as e:
        W.take(flat, "encoder.fc.weight", (6, 4), transpose=True, prefixes=("vision_model.",))
    msg = str(e.value)
    assert "vision_model.encoder.fc.weight" in msg and "(6, 4)" in msg and "(4, 6)" in msg
    assert str(tmp_path / "model.safetensors") in msg
    with pytest.raises(CheckpointError, match=r"'encoder\.fc\.bias'.*similar keys.*fc\.weight"):
        W.take(flat, "encoder.fc.bias", (6,), prefixes=("vision_model.",))
    # Plain dicts work too (no file to name).
    with pytest.raises(CheckpointError, match=r"expected shape \(3,\), found \(2,\)"):
        W.take({"b": np.zeros(2)}, "b", (3,))


def test_take_records_what_it_read_and_unexpected_tensors_are_reported():
    flat = {f"model.layers.{i}.w": np.zeros(2) for i in range(8)}
    flat.update({"model.norm.weight": np.zeros(2), "vision.x": np.zeros(1), "rope.inv_freq": np.zeros(1)})
    used: set[str] = set()
    for key in ("layers.0.w", "layers.1.w", "norm.weight"):
        W.take(flat, key, (2,), prefixes=("", "model."), used=used)
    assert used == {"model.layers.0.w", "model.layers.1.w", "model.norm.weight"}
    assert W.matched_prefix(flat, "norm.weight", ("", "model.")) == "model."
    assert W.matched_prefix(flat, "lm_head.weight", ("", "model.")) is None
    # six unread layers + two strays: the first five named, then the count says the rest
    with pytest.raises(CheckpointError) as e:
        W.check_unexpected(flat, used, what="lm")
    msg = str(e.value)
    assert msg.startswith("lm: 8 unexpected tensor(s)") and "\n" not in msg
    assert "'model.layers.2.w'" in msg and "'model.layers.6.w', ..." in msg and "strict=False" in msg
    # scope restricts the check to one part of the file; skip patterns (fnmatch) mark known extras
    with pytest.raises(CheckpointError, match=r"6 unexpected.*'model.layers.2.w'"):
        W.check_unexpected(flat, used, scope="model.")
    assert W.check_unexpected(flat, used, skip=("model.layers.*", "vision.*", "*.inv_freq")) == []
    # strict=False: the same names, as a warning, and returned
    with pytest.warns(UserWarning, match=r"2 unexpected tensor\(s\).*'rope.inv_freq', 'vision.x'"):
        got = W.check_unexpected(flat, used, skip=("model.*",), strict=False)
    assert got == ["rope.inv_freq", "vision.x"]


def test_flatten_unflatten():
    tree = {"embed_tokens": {"weight": 1}, "layers": [{"q": {"kernel": 2}}, {"q": {"kernel": 3}}],
            "norm": {"weight": 4}, "frozen": None}
    flat = W.flatten(tree)
    assert flat == {"embed_tokens.weight": 1, "layers.0.q.kernel": 2, "layers.1.q.kernel": 3,
                    "norm.weight": 4}
    back = W.unflatten(flat)
    assert back == {k: v for k, v in tree.items() if k != "frozen"}
    assert isinstance(back["layers"], list)
    # Eleven layers: "10" must sort after "9".
    many = W.unflatten({f"layers.{i}.w": i for i in range(11)})
    assert [d["w"] for d in many["layers"]] == list(range(11))
    with pytest.raises(ValueError, match="not 0..n-1"):
        W.unflatten({"layers.0.w": 0, "layers.2.w": 2})
    with pytest.raises(ValueError, match="both a leaf and a subtree"):
        W.unflatten({"a": 1, "a.b": 2})
    with pytest.raises(ValueError, match="mixes"):
        W.unflatten({"a.0": 1, "a.x": 2})
    with pytest.raises(ValueError, match="'a.b'"):
        W.flatten({"a.b": 1})
