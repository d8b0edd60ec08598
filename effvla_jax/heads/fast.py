"""FAST substrate: action tokens decoded autoregressively through the LM itself.

FAST token f in [0, V) is LM token `offset + f` (the V ids just below `fast_token_end`, by default
the end of the LM vocabulary; for Qwen2.5 the policy puts them below the first special token so
ChatML ids stay intact). The sequence ends with `eos_id`.

Training: next-token loss over [prefix, FAST tokens] with the LM's full output layer; the hidden
state at the last valid prefix position predicts the first FAST token, FAST token i predicts
token i+1, the last one predicts EOS.
Inference: prefill the prefix, then greedy decode inside `lax.while_loop` with a fixed-size KV
buffer [B, P + M, K, D] per layer (slots past the written ones are masked), until every row has
emitted EOS or M tokens exist; the argmax runs over the V FAST ids + EOS only (constrained
decoding; it also avoids a full-vocabulary matmul per step). Then `fast_tokenizer.decode_jax`.

Axis legend: B batch, P prefix tokens, M max FAST tokens, E hidden, K kv heads, D head dim,
V FAST vocabulary, W LM vocabulary.
"""

from __future__ import annotations

import hashlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from effvla_jax import fast_tokenizer, language
from effvla_jax.heads.common import HeadConfig, Params, mlp2_init


class FrozenTokenizer:
    """Hashable wrapper of a fitted FAST tokenizer, so it can sit in a frozen (static) config.

    Equality and hash go by a digest of the tables' bytes; the tables become jit constants.
    """

    __slots__ = ("tok", "digest")

    def __init__(self, tok: Any):
        h = hashlib.sha256()
        items = tok._asdict().items() if hasattr(tok, "_asdict") else enumerate(tok)
        for name, v in items:
            h.update(str(name).encode())
            if isinstance(v, np.ndarray):
                h.update(str((v.shape, v.dtype.str)).encode())
                h.update(np.ascontiguousarray(v).tobytes())
            else:
                h.update(repr(v).encode())
        self.tok = tok
        self.digest = h.hexdigest()

    def __hash__(self) -> int:
        return hash(self.digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, FrozenTokenizer) and other.digest == self.digest

    def __repr__(self) -> str:
        return f"FrozenTokenizer({self.digest[:12]})"


def init(key: jax.Array, hcfg: HeadConfig, hidden: int, proprio_dim: int, dtype=jnp.float32) -> Params:
    """FAST has no head of its own; only the proprio encoder (a token in the LM prefix)."""
    if hcfg.kind != "fast":
        raise ValueError(f"heads.fast.init: HeadConfig.kind is {hcfg.kind!r}, expected 'fast'")
    if not proprio_dim:
        return {}
    return {"state_encoder": mlp2_init(key, proprio_dim, hcfg.decoder_hidden, hidden, dtype)}


def check_ids(lm_cfg: language.LanguageConfig, offset: int, vocab: int, eos_id: int) -> None:
    if offset < 0 or offset + vocab > lm_cfg.vocab_size:
        raise ValueError(f"FAST ids [{offset}, {offset + vocab}) do not fit the LM vocabulary "
                         f"of {lm_cfg.vocab_size}")
    if offset <= eos_id < offset + vocab or not 0 <= eos_id < lm_cfg.vocab_size:
        raise ValueError(f"FAST eos id {eos_id} must be an LM id outside the FAST range "
                         f"[{offset}, {offset + vocab})")


def last_valid_index(valid: jax.Array) -> jax.Array:
    """Index [B] of the last True in each row of valid [B, P] (0 if none)."""
    P = valid.shape[1]
    return (P - 1 - jnp.argmax(valid[:, ::-1], axis=1)).astype(jnp.int32)


def _output_rows(lm_params: Params, lm_cfg: language.LanguageConfig) -> jax.Array:
    if lm_cfg.tie_embeddings:
        return lm_params["embed_tokens"]["weight"]
    return lm_params["lm_head"]["weight"]


# ----------------------------------------------------------------------------- training

def encode_actions(tok: FrozenTokenizer, fast_cfg: Any, actions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """FAST-encode a batch of chunks [B, C, A] on the host (pure_callback; the BPE is numpy).

    Returns ids [B, M] int32 and mask [B, M] bool; sequences longer than M are truncated.
    """
    B = actions.shape[0]
    M = fast_cfg.max_tokens

    def host(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(a, np.float32)
        ids = np.zeros((a.shape[0], M), np.int32)
        mask = np.zeros((a.shape[0], M), bool)
        for b in range(a.shape[0]):
            t = np.asarray(fast_tokenizer.encode(tok.tok, a[b]), np.int32)[:M]
            ids[b, :len(t)] = t
            mask[b, :len(t)] = True
        return ids, mask

    out = (jax.ShapeDtypeStruct((B, M), jnp.int32), jax.ShapeDtypeStruct((B, M), jnp.bool_))
    return jax.pure_callback(host, out, actions.astype(jnp.float32), vmap_method="sequential")


def ntp_loss(lm_params: Params, lm_cfg: language.LanguageConfig, prefix_embeds: jax.Array,
             prefix_positions: jax.Array, prefix_valid: jax.Array, fast_ids: jax.Array,
             fast_mask: jax.Array, offset: int, eos_id: int) -> tuple[jax.Array, dict]:
    """Mean next-token NLL over the FAST tokens and the closing EOS."""
    B, P, _ = prefix_embeds.shape
    M = fast_ids.shape[1]
    fast_mask = fast_mask.astype(bool)
    n = jnp.sum(fast_mask.astype(jnp.int32), axis=1)                      # [B]
    lm_ids = jnp.where(fast_mask, fast_ids.astype(jnp.int32) + offset, eos_id)
    n_valid = jnp.sum(prefix_valid.astype(jnp.int32), axis=1)
    embeds = jnp.concatenate([prefix_embeds, language.embed(lm_params, lm_cfg, lm_ids).astype(
        prefix_embeds.dtype)], axis=1)
    positions = jnp.concatenate([prefix_positions, n_valid[:, None] + jnp.arange(M)[None]], axis=1)
    valid = jnp.concatenate([prefix_valid.astype(bool), fast_mask], axis=1)
    mask = language.attention_mask(valid, valid, causal=True)
    hidden, _ = language.forward(lm_params, lm_cfg, embeds, positions, mask)
    li = last_valid_index(prefix_valid)
    h_last = jnp.take_along_axis(hidden, li[:, None, None], axis=1)      # [B, 1, E]
    h = jnp.concatenate([h_last, hidden[:, P:]], axis=1)                 # [B, M + 1, E]
    j = jnp.arange(M + 1)[None]
    targets = jnp.where(j < n[:, None], jnp.pad(lm_ids, ((0, 0), (0, 1))), eos_id)
    weight = (j <= n[:, None]).astype(jnp.float32)
    logits = language.logits(lm_params, lm_cfg, h)                        # [B, M + 1, W] fp32
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    denom = jnp.maximum(jnp.sum(weight), 1.0)
    loss = jnp.sum(nll * weight) / denom
    acc = jnp.sum((jnp.argmax(logits, -1) == targets) * weight) / denom
    return loss, {"nll": loss, "token_acc": acc, "fast_len": jnp.mean(n.astype(jnp.float32))}


# ----------------------------------------------------------------------------- inference

def greedy_decode(lm_params: Params, lm_cfg: language.LanguageConfig, prefix_embeds: jax.Array,
                  prefix_positions: jax.Array, prefix_valid: jax.Array, offset: int, vocab: int,
                  eos_id: int, max_tokens: int, step_cfg: language.LanguageConfig | None = None
                  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Greedy FAST decoding. Returns (FAST ids [B, M] int32, valid [B, M] bool, steps run).

    step_cfg: the LM config of the one-token steps (e.g. another attention kernel); default lm_cfg.
    """
    step_cfg = lm_cfg if step_cfg is None else step_cfg
    B, P, _ = prefix_embeds.shape
    M = max_tokens
    prefix_valid = prefix_valid.astype(bool)
    mask = language.attention_mask(prefix_valid, prefix_valid, causal=True)
    hidden, kv = language.forward(lm_params, lm_cfg, prefix_embeds, prefix_positions, mask)
    n_valid = jnp.sum(prefix_valid.astype(jnp.int32), axis=1)

    # Output rows of the allowed tokens only: FAST ids then EOS (index V).
    rows = _output_rows(lm_params, lm_cfg)
    w_sub = jnp.concatenate([jax.lax.dynamic_slice_in_dim(rows, offset, vocab, 0),
                             rows[eos_id:eos_id + 1]], axis=0)           # [V + 1, E]

    def pick(h: jax.Array) -> jax.Array:                                 # h [B, E] -> sub-id [B]
        s = jnp.einsum("be,ve->bv", h, w_sub.astype(h.dtype), preferred_element_type=jnp.float32)
        return jnp.argmax(s, axis=-1).astype(jnp.int32)

    def to_lm(sub: jax.Array) -> jax.Array:
        return jnp.where(sub == vocab, eos_id, sub + offset)

    li = last_valid_index(prefix_valid)
    first = pick(jnp.take_along_axis(hidden, li[:, None, None], axis=1)[:, 0])
    pad = jnp.zeros((B, M) + kv[0][0].shape[2:], kv[0][0].dtype)
    kbuf = tuple(jnp.concatenate([k, pad], axis=1) for k, _ in kv)
    vbuf = tuple(jnp.concatenate([v, pad], axis=1) for _, v in kv)
    out = jnp.zeros((B, M), jnp.int32).at[:, 0].set(first)
    done = first == vocab
    slot = jnp.arange(P + M)[None, :]
    prefix_valid_full = jnp.pad(prefix_valid, ((0, 0), (0, M)))

    def cond(c):
        i, _, done, _, _ = c
        return (i < M - 1) & ~jnp.all(done)

    def body(c):
        i, out, done, kbuf, vbuf = c
        tok = to_lm(jax.lax.dynamic_index_in_dim(out, i, axis=1, keepdims=False))
        x = language.embed(lm_params, lm_cfg, tok[:, None]).astype(prefix_embeds.dtype)
        pos = (n_valid + i)[:, None]
        seen = jnp.where(slot < P, prefix_valid_full, (slot >= P) & (slot < P + i))
        m = jnp.concatenate([seen, jnp.ones((B, 1), bool)], axis=1)[:, None, :]
        h, new = language.forward(lm_params, step_cfg, x, pos, m, cache=tuple(zip(kbuf, vbuf)))
        kbuf = tuple(jax.lax.dynamic_update_slice_in_dim(b, k.astype(b.dtype), P + i, axis=1)
                     for b, (k, _) in zip(kbuf, new))
        vbuf = tuple(jax.lax.dynamic_update_slice_in_dim(b, v.astype(b.dtype), P + i, axis=1)
                     for b, (_, v) in zip(vbuf, new))
        nxt = jnp.where(done, vocab, pick(h[:, 0]))                      # rows already done stay EOS
        out = jax.lax.dynamic_update_index_in_dim(out, nxt, i + 1, axis=1)
        return i + 1, out, done | (nxt == vocab), kbuf, vbuf

    steps, out, _, _, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), out, done, kbuf, vbuf))
    is_eos = out == vocab
    length = jnp.where(jnp.any(is_eos, 1), jnp.argmax(is_eos, 1), M)
    valid = jnp.arange(M)[None] < length[:, None]
    ids = jnp.where(valid, out, 0).astype(jnp.int32)
    return ids, valid, steps + 1


def synthetic_chunks(fast_cfg: Any, n: int = 512, seed: int = 0) -> np.ndarray:
    """Smooth random chunks [n, chunk, action_dim] in [-1, 1] (quadratics in time per dimension):
    stand-in demo data to fit a FAST tokenizer for random-weight latency runs and tests."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, fast_cfg.chunk)[None, :, None]
    a, b, c = (rng.uniform(-s, s, (n, 1, fast_cfg.action_dim)) for s in (0.8, 0.4, 0.2))
    return np.clip(a + b * t + c * t * t, -1.0, 1.0).astype(np.float32)


_SYNTH: dict[Any, Any] = {}


def synthetic_tokenizer(fast_cfg: Any) -> Any:
    """A FAST tokenizer fitted on `synthetic_chunks` (cached per FastConfig)."""
    if fast_cfg not in _SYNTH:
        _SYNTH[fast_cfg] = fast_tokenizer.fit(synthetic_chunks(fast_cfg), fast_cfg)
    return _SYNTH[fast_cfg]
