"""SigLIP / SigLIP2 tower: shapes, patch order, conv-as-matmul, naflex resize and padding, errors."""

import dataclasses
import math
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from effvla_jax import vision as V
from effvla_jax.weights import CheckpointError, load_checkpoint, read_config

FIX = os.path.join(os.path.dirname(__file__), "..", "fixtures", "parity")
RNG = np.random.default_rng(0)

FIXED = V.VisionConfig(hidden_size=32, intermediate_size=48, num_layers=2, num_heads=4, patch_size=4,
                       image_size=16)
NAFLEX = dataclasses.replace(FIXED, naflex=True, num_patches=16)
APPLY = jax.jit(V.apply, static_argnums=1)
NAF = jax.jit(V.apply_naflex, static_argnums=(1, 3))


def _randomised(cfg, seed=0):
    """Random init with non-trivial biases and LayerNorm gains."""
    p = jax.jit(V.init, static_argnums=1)(jax.random.key(seed), cfg)
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(x + 0.2 * rng.standard_normal(x.shape, np.float32)), p)


@pytest.fixture(scope="module")
def params():
    return _randomised(FIXED)


def _images(b, h, w, c=3):
    return RNG.uniform(-1, 1, (b, h, w, c)).astype(np.float32)


def test_shapes_and_no_head(params):
    x, pooled = APPLY(params, FIXED, _images(2, 16, 16))
    assert x.shape == (2, 16, 32) and pooled.shape == (2, 32)
    no_head = dataclasses.replace(FIXED, use_head=False)
    p = jax.jit(V.init, static_argnums=1)(jax.random.key(0), no_head)
    assert "head" not in p
    x2, pooled2 = APPLY(p, no_head, _images(1, 16, 16))
    assert x2.shape == (1, 16, 32) and pooled2 is None
    pn = jax.eval_shape(lambda k: V.init(k, NAFLEX), jax.random.key(0))
    assert pn["embeddings"]["position_embedding"]["weight"].shape == (16, 32)
    assert pn["embeddings"]["patch_embedding"]["kernel"].shape == (48, 32)


def test_patchify_matches_processor_order():
    """Siglip2's processor: (C, H, W) -> reshape (C, h, P, w, P) -> (h, w, P, P, C) -> rows."""
    img = _images(1, 8, 12)
    P = 4
    chw = img[0].transpose(2, 0, 1)
    ref = chw.reshape(3, 2, P, 3, P).transpose(1, 3, 2, 4, 0).reshape(6, -1)
    np.testing.assert_array_equal(V.patchify(img, P)[0], ref)
    # patch (r, c) holds pixels [r*P:(r+1)*P, c*P:(c+1)*P], (py, px, ch) fastest last
    got = np.asarray(V.patchify(img, P))[0].reshape(2, 3, P, P, 3)
    np.testing.assert_array_equal(got[1, 2], img[0, 4:8, 8:12])


def test_conv_kernel_conversion_equals_conv2d():
    """params_from_hf turns the HF Conv2d kernel [E, C, P, P] into our matmul kernel; the
    matmul over patchify rows must equal the real strided convolution."""
    E, C, P = 5, 3, 4
    w = RNG.standard_normal((E, C, P, P)).astype(np.float32)
    b = RNG.standard_normal((E,)).astype(np.float32)
    cfg = V.VisionConfig(hidden_size=E, intermediate_size=4, num_layers=1, num_heads=1, patch_size=P,
                         image_size=8, use_head=False)
    p = V.init(jax.random.key(0), cfg)
    flat = {"vision_model." + k: np.asarray(v) for k, v in _hf_names(p).items()}
    flat["vision_model.embeddings.patch_embedding.weight"] = w
    flat["vision_model.embeddings.patch_embedding.bias"] = b
    loaded = V.params_from_hf(flat, cfg)["embeddings"]["patch_embedding"]
    img = _images(2, 8, 8)
    ours = V.patchify(img, P) @ loaded["kernel"] + loaded["bias"]
    conv = jax.lax.conv_general_dilated(img.transpose(0, 3, 1, 2), w, (P, P), "VALID",
                                        dimension_numbers=("NCHW", "OIHW", "NCHW"))
    conv = np.asarray(conv).reshape(2, E, 4).transpose(0, 2, 1) + b
    np.testing.assert_allclose(ours, conv, atol=1e-5)


def _hf_names(p):
    """Our tree -> flat HF names (kernels transposed back), enough for params_from_hf."""
    from effvla_jax.weights import flatten
    out = {}
    for k, v in flatten(p).items():
        v = np.asarray(v)
        if k.endswith(".kernel"):
            k, v = k[:-len("kernel")] + "weight", v.T
        elif k.endswith("in_proj_kernel"):
            k, v = k.replace("in_proj_kernel", "in_proj_weight"), v.T
        out[k] = v
    return out


@pytest.mark.parametrize("n_in,n_out", [(16, 16), (4, 9), (16, 5), (7, 3), (5, 1), (3, 8)])
def test_resize_matrix_is_antialiased_bilinear(n_in, n_out):
    w = V._aa_bilinear_matrix(n_in, n_out)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
    assert (w >= 0).all()
    if n_in == n_out:
        np.testing.assert_array_equal(w, np.eye(n_in))
    # independent implementation: jax.image.resize with antialias (the torch numbers are in test_parity)
    x = RNG.standard_normal((n_in,)).astype(np.float32)
    ref = jax.image.resize(x, (n_out,), method="linear", antialias=True)
    np.testing.assert_allclose(w @ x, ref, atol=1e-5)
    if n_out < n_in:  # downscaling averages over more than 2 taps (antialias), plain bilinear would not
        assert ((w > 0).sum(1) > 2).any()


def test_naflex_padding_is_invisible():
    p = _randomised(NAFLEX, 1)
    shapes = ((3, 5), (4, 4), (2, 2))
    imgs = [_images(1, h * 4, w * 4)[0] for h, w in shapes]
    N = 20
    patches = np.zeros((3, N, 48), np.float32)
    mask = np.zeros((3, N), bool)
    for i, im in enumerate(imgs):
        pp = np.asarray(V.patchify(im[None], 4))[0]
        patches[i, :len(pp)] = pp
        mask[i, :len(pp)] = True
    x, pooled = NAF(p, NAFLEX, patches, shapes, mask)
    # garbage in the padded slots changes nothing on the real patches or the pooled output
    noisy = np.where(mask[..., None], patches, RNG.standard_normal(patches.shape).astype(np.float32) * 5)
    x2, pooled2 = NAF(p, NAFLEX, noisy, shapes, mask)
    m = mask[..., None]
    np.testing.assert_allclose(np.where(m, x2, 0), np.where(m, x, 0), atol=1e-5)
    np.testing.assert_allclose(pooled2, pooled, atol=1e-5)
    # each image alone, unpadded, gives the same features
    for i, (h, w) in enumerate(shapes):
        n = h * w
        xi, pi = NAF(p, NAFLEX, patches[i:i + 1, :n], ((h, w),), mask[i:i + 1, :n])
        np.testing.assert_allclose(xi[0], x[i, :n], atol=1e-5)
        np.testing.assert_allclose(pi[0], pooled[i], atol=1e-5)
    # ... and the mask matters: unmasking the padding changes the pooled output
    _, pooled3 = NAF(p, NAFLEX, noisy, shapes, np.ones_like(mask))
    assert np.abs(pooled3 - pooled).max() > 1e-3


def test_naflex_at_native_grid_equals_fixed_resolution(params):
    """Same weights: naflex with the position grid's own shape == the fixed-res model."""
    imgs = _images(2, 16, 16)
    x, pooled = APPLY(params, FIXED, imgs)
    xn, pn = NAF(params, NAFLEX, V.patchify(imgs, 4), ((4, 4), (4, 4)), np.ones((2, 16), bool))
    np.testing.assert_allclose(xn, x, atol=1e-5)
    np.testing.assert_allclose(pn, pooled, atol=1e-5)
    # the native shape leaves the table as is; another shape of the same patch count does not
    table = params["embeddings"]["position_embedding"]["weight"]
    np.testing.assert_allclose(V.resize_positions(table, ((4, 4),), 16)[0], table, atol=1e-6)
    assert np.abs(V.resize_positions(table, ((2, 8),), 16)[0] - table).max() > 1e-2


def test_bf16_params_run_close_to_fp32(params):
    imgs = _images(2, 16, 16)
    p16 = jax.tree.map(lambda x: x.astype(jnp.bfloat16), params)
    x32, pool32 = APPLY(params, FIXED, imgs)
    x16, pool16 = APPLY(p16, FIXED, imgs)
    assert x16.dtype == jnp.bfloat16 and np.isfinite(np.asarray(x16, np.float32)).all()
    err = np.abs(np.asarray(pool16, np.float32) - pool32).max() / np.abs(pool32).max()
    assert err < 0.05, err


def test_bad_config_and_inputs_raise_clearly(params):
    with pytest.raises(ValueError, match="divisible by num_heads"):
        dataclasses.replace(FIXED, num_heads=5)
    with pytest.raises(ValueError, match="must be a square"):
        dataclasses.replace(NAFLEX, num_patches=15)
    with pytest.raises(ValueError, match="smaller than patch_size"):
        dataclasses.replace(FIXED, image_size=3)
    with pytest.raises(ValueError, match="'gelu_tanh'.*supported: silu"):
        dataclasses.replace(FIXED, hidden_act="gelu_tanh")
    with pytest.raises(ValueError, match="attn_impl"):
        dataclasses.replace(FIXED, attn_impl="flash")
    with pytest.raises(ValueError, match=r"expected pixel_values \[B, 16, 16, 3\]"):
        V.apply(params, FIXED, _images(1, 16, 16).transpose(0, 3, 1, 2))
    with pytest.raises(TypeError, match="normalise uint8"):
        V.apply(params, FIXED, np.zeros((1, 16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="use apply_naflex"):
        V.apply(params, NAFLEX, _images(1, 16, 16))
    with pytest.raises(ValueError, match="use apply"):
        V.apply_naflex(params, FIXED, np.zeros((1, 4, 48), np.float32), ((2, 2),), np.ones((1, 4), bool))
    with pytest.raises(ValueError, match="needs 6 patches, only 4 slots"):
        V.apply_naflex(params, NAFLEX, np.zeros((1, 4, 48), np.float32), ((2, 3),), np.ones((1, 4), bool))
    with pytest.raises(ValueError, match="2 spatial_shapes for a batch of 1"):
        V.apply_naflex(params, NAFLEX, np.zeros((1, 4, 48), np.float32), ((2, 2), (1, 1)),
                       np.ones((1, 4), bool))
    with pytest.raises(ValueError, match="patches must be"):
        V.apply_naflex(params, NAFLEX, np.zeros((1, 4, 47), np.float32), ((2, 2),), np.ones((1, 4), bool))
    with pytest.raises(ValueError, match="not a multiple of patch size"):
        V.patchify(_images(1, 10, 8), 4)


def test_config_from_hf_and_bad_checkpoints():
    c = V.config_from_hf(read_config(os.path.join(FIX, "siglip2")))
    assert c.naflex and c.num_patches == 16 and c.patch_size == 4
    c = V.config_from_hf(read_config(os.path.join(FIX, "siglip")))
    assert not c.naflex and c.image_size == 32 and c.patch_size == 8
    full = {"model_type": "siglip", "vision_config": {"hidden_size": 8, "intermediate_size": 4,
            "num_hidden_layers": 1, "num_attention_heads": 2, "image_size": 32, "patch_size": 8}}
    assert V.config_from_hf(full).hidden_size == 8
    with pytest.raises(ValueError, match="num_attention_heads"):
        V.config_from_hf({"hidden_size": 8, "intermediate_size": 4, "num_hidden_layers": 1})
    flat = dict(load_checkpoint(os.path.join(FIX, "siglip")))
    key = next(k for k in flat if k.endswith("encoder.layers.1.mlp.fc2.bias"))
    with pytest.raises(CheckpointError, match="encoder.layers.1.mlp.fc2.bias"):
        V.params_from_hf({k: v for k, v in flat.items() if k != key}, c)
    key = next(k for k in flat if k.endswith("head.attention.in_proj_weight"))
    with pytest.raises(CheckpointError, match="head.attention.in_proj_weight"):
        V.params_from_hf({**flat, key: flat[key][:, :-1]}, c)
    with pytest.raises(CheckpointError, match="position_embedding.weight"):
        V.params_from_hf(flat, dataclasses.replace(c, image_size=40))


# ----------------------------------------------------------------------------- HF loader gaps

SMALL = V.VisionConfig(hidden_size=16, intermediate_size=24, num_layers=2, num_heads=2, patch_size=7,
                       image_size=28)


def _siglip_checkpoint(cfg, seed=0, prefix=""):
    """A random checkpoint in HF SiglipVisionModel's layout, numpy only: HF names, Linear weights
    [out, in], the Conv2d patch kernel [E, C, P, P], LayerNorm gains near 1, non-zero biases."""
    E, F, C, P = cfg.hidden_size, cfg.intermediate_size, cfg.num_channels, cfg.patch_size

    def lin(name, n_in, n_out):
        return {name + ".weight": (n_out, n_in), name + ".bias": (n_out,)}

    def ln(name):
        return {name + ".weight": (E,), name + ".bias": (E,)}

    shapes = {"embeddings.patch_embedding.weight": (E, C, P, P), "embeddings.patch_embedding.bias": (E,),
              "embeddings.position_embedding.weight": (cfg.position_table_size, E), **ln("post_layernorm")}
    for i in range(cfg.num_layers):
        pre = f"encoder.layers.{i}."
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            shapes.update(lin(pre + "self_attn." + n, E, E))
        shapes.update({**ln(pre + "layer_norm1"), **ln(pre + "layer_norm2"),
                       **lin(pre + "mlp.fc1", E, F), **lin(pre + "mlp.fc2", F, E)})
    if cfg.use_head:
        shapes.update({"head.probe": (1, 1, E), "head.attention.in_proj_weight": (3 * E, E),
                       "head.attention.in_proj_bias": (3 * E,), **lin("head.attention.out_proj", E, E),
                       **ln("head.layernorm"), **lin("head.mlp.fc1", E, F), **lin("head.mlp.fc2", F, E)})
    rng = np.random.default_rng(seed)
    out = {}
    for k, shape in shapes.items():
        x = rng.standard_normal(shape)
        if "norm" in k and k.endswith(".weight"):
            x = 1.0 + 0.1 * x
        elif len(shape) > 1 and "position" not in k:
            x = x / math.sqrt(np.prod(shape[1:]))
        else:
            x = 0.2 * x
        out[prefix + k] = x.astype(np.float32)
    return out


def _strictly(fn, *args, **kw):
    """fn(*args, **kw) with any warning an error: a strict load must load without a word."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return fn(*args, **kw)


def test_image_size_not_a_multiple_of_patch_size_is_cropped_as_hf():
    """HF's Conv2d(stride = kernel = P, no padding) drops the last S % P pixel rows and columns;
    our tower must give exactly the model run on the image cropped to (S // P) * P."""
    # 30 px at patch 7: 4 x 4 patches and 2 leftover pixel rows / columns (so400m-patch14-384 in small)
    crop = dataclasses.replace(SMALL, image_size=30)
    assert crop.grid_size == 4 and crop.position_table_size == 16
    flat = _siglip_checkpoint(crop)
    p30 = V.params_from_hf(flat, crop)
    p28 = V.params_from_hf(flat, SMALL)  # the same tensors fit the cropped config
    img = _images(2, 30, 30)
    x, pooled = APPLY(p30, crop, img)
    assert x.shape == (2, 16, 16) and pooled.shape == (2, 16)
    x_ref, pooled_ref = APPLY(p28, SMALL, img[:, :28, :28])
    np.testing.assert_allclose(x, x_ref, atol=1e-6)
    np.testing.assert_allclose(pooled, pooled_ref, atol=1e-6)
    # the leftover pixels (right and bottom) do not influence the output; the kept ones do
    noisy = img.copy()
    noisy[:, 28:] = 5 * RNG.standard_normal(noisy[:, 28:].shape)
    noisy[:, :, 28:] = 5 * RNG.standard_normal(noisy[:, :, 28:].shape)
    x2, pooled2 = APPLY(p30, crop, noisy)
    np.testing.assert_array_equal(x2, x)
    np.testing.assert_array_equal(pooled2, pooled)
    shifted = img.copy()
    shifted[:, :2] = 0.0
    assert np.abs(APPLY(p30, crop, shifted)[0] - x).max() > 1e-3
    # the patch embedding equals the strided VALID convolution of the uncropped image (HF's Conv2d)
    pe = p30["embeddings"]["patch_embedding"]
    ours = V.patchify(V.crop_to_patches(img, 7), 7) @ pe["kernel"] + pe["bias"]
    conv = jax.lax.conv_general_dilated(img.transpose(0, 3, 1, 2), flat["embeddings.patch_embedding.weight"],
                                        (7, 7), "VALID", dimension_numbers=("NCHW", "OIHW", "NCHW"))
    conv = np.asarray(conv).reshape(2, 16, 16).transpose(0, 2, 1) + flat["embeddings.patch_embedding.bias"]
    np.testing.assert_allclose(ours, conv, atol=1e-5)
    # the real layout: google/siglip-so400m-patch14-384 is 27 x 27 patches
    so = V.config_from_hf({"model_type": "siglip_vision_model", "hidden_size": 1152,
                           "intermediate_size": 4304, "num_hidden_layers": 27, "num_attention_heads": 16,
                           "image_size": 384, "patch_size": 14, "hidden_act": "gelu_pytorch_tanh"})
    assert so.grid_size == 27 and so.position_table_size == 729
    shapes = jax.eval_shape(lambda: V.init(jax.random.key(0), dataclasses.replace(so, num_layers=1)))
    out = jax.eval_shape(lambda p, im: V.apply(p, dataclasses.replace(so, num_layers=1), im), shapes,
                         jax.ShapeDtypeStruct((1, 384, 384, 3), jnp.float32))
    assert out[0].shape == (1, 729, 1152)


def _np_layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * w + b


def test_hidden_act_is_read_and_used():
    assert V.config_from_hf(read_config(os.path.join(FIX, "siglip"))).hidden_act == "gelu_pytorch_tanh"
    assert V.config_from_hf(read_config(os.path.join(FIX, "siglip2"))).hidden_act == "gelu_pytorch_tanh"
    hub = {"hidden_size": 8, "intermediate_size": 4, "num_hidden_layers": 1, "num_attention_heads": 2,
           "image_size": 32, "patch_size": 8}
    assert V.config_from_hf(hub).hidden_act == "gelu_pytorch_tanh"  # SigLIP's default
    assert V.config_from_hf({**hub, "hidden_act": "quick_gelu"}).hidden_act == "quick_gelu"
    with pytest.raises(ValueError, match="unsupported activation 'xielu'; supported: .*gelu_pytorch_tanh"):
        V.config_from_hf({**hub, "hidden_act": "xielu"})
    # one encoder layer with its attention output zeroed is x + fc2(act(fc1(LN2(x)))): numpy reference
    quick = dataclasses.replace(SMALL, hidden_act="quick_gelu")
    layer = V.params_from_hf(_siglip_checkpoint(SMALL, seed=3), SMALL)["encoder"]["layers"][0]
    out_proj = layer["self_attn"]["out_proj"]
    layer = {**layer, "self_attn": {**layer["self_attn"], "out_proj": jax.tree.map(np.zeros_like, out_proj)}}
    x = RNG.standard_normal((1, 5, 16)).astype(np.float32)
    mask = np.ones((1, 5, 5), bool)
    run = jax.jit(V._encoder_layer, static_argnums=1)
    got = run(layer, quick, x, mask)
    m, ln2 = layer["mlp"], layer["layer_norm2"]
    h = _np_layer_norm(x, ln2["weight"], ln2["bias"], SMALL.layer_norm_eps)
    h = h @ m["fc1"]["kernel"] + m["fc1"]["bias"]
    ref = x + (h / (1 + np.exp(-1.702 * h))) @ m["fc2"]["kernel"] + m["fc2"]["bias"]
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert np.abs(run(layer, SMALL, x, mask) - got).max() > 1e-3  # the default tanh GELU differs


def test_unexpected_tensors_are_an_error_naming_them(tmp_path):
    cfg = SMALL
    deeper = _siglip_checkpoint(dataclasses.replace(cfg, num_layers=3))  # one layer more than cfg
    with pytest.raises(CheckpointError, match=r"16 unexpected tensor\(s\).*"
                                              r"'encoder.layers.2.layer_norm1.bias'.*strict=False"):
        V.params_from_hf(deeper, cfg)
    with pytest.warns(UserWarning, match="16 unexpected.*encoder.layers.2"):
        loose = V.params_from_hf(deeper, cfg, strict=False)
    assert len(loose["encoder"]["layers"]) == 2
    # any stray tensor counts, and load_hf from disk names the file
    from effvla_jax.weights import save_safetensors
    save_safetensors(tmp_path / "model.safetensors", {**_siglip_checkpoint(cfg), "extra.scale": np.ones(1)})
    (tmp_path / "config.json").write_text(
        '{"model_type": "siglip_vision_model", "hidden_size": 16, "intermediate_size": 24, '
        '"num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 28, "patch_size": 7}')
    with pytest.raises(CheckpointError, match=r"model.safetensors: 1 unexpected tensor\(s\).*'extra.scale'"):
        V.load_hf(str(tmp_path))
    with pytest.warns(UserWarning, match="'extra.scale'"):
        V.load_hf(str(tmp_path), strict=False)


def test_known_extra_parts_of_hf_checkpoints_are_skipped():
    cfg = SMALL
    tower = _siglip_checkpoint(cfg)
    ref = V.params_from_hf(tower, cfg)
    # SiglipModel: the text tower and the logit scale / bias beside vision_model.*
    full = {**{"vision_model." + k: v for k, v in tower.items()},
            "text_model.embeddings.token_embedding.weight": np.ones((7, 16), np.float32),
            "text_model.head.weight": np.ones((16, 16), np.float32),
            "logit_scale": np.ones((1,), np.float32), "logit_bias": np.zeros((1,), np.float32)}
    got = _strictly(V.params_from_hf, full, cfg)
    jax.tree.map(np.testing.assert_array_equal, got, ref)
    # a config without the MAP head skips the checkpoint's head, with or without the prefix
    for flat in (tower, full):
        assert "head" not in _strictly(V.params_from_hf, flat, dataclasses.replace(cfg, use_head=False))
    # a VLM: the tower under vision_tower.vision_model., the rest is the VLM's other parts
    vlm = {**{"vision_tower.vision_model." + k: v for k, v in tower.items()},
           "language_model.model.embed_tokens.weight": np.ones((7, 16), np.float32),
           "multi_modal_projector.linear.weight": np.ones((16, 16), np.float32)}
    _strictly(V.params_from_hf, vlm, cfg)
    # ... but inside the tower the check holds
    vlm["vision_tower.vision_model.encoder.layers.2.mlp.fc1.bias"] = np.zeros((24,), np.float32)
    with pytest.raises(CheckpointError, match="'vision_tower.vision_model.encoder.layers.2.mlp.fc1.bias'"):
        V.params_from_hf(vlm, cfg)
    # the committed HF fixtures load strictly
    for name in ("siglip", "siglip2"):
        d = os.path.join(FIX, name)
        _strictly(V.load_hf, d)
