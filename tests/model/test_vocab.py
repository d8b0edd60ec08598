"""The reduced vocabulary (effvla_jax/vocab.py): the sim map is current, covers every instruction and
LIBERO-Plus rewrite, survives a checkpoint, and the configs that use it are consistent."""
from __future__ import annotations

import json

import numpy as np
import pytest

from effvla_jax import checkpoint, policy, prompt, scales, vocab
from effvla_jax.tokenizer import QwenTokenizer
from perturbations import language


@pytest.fixture(scope="module")
def tok():
    return QwenTokenizer.load()


@pytest.fixture(scope="module")
def doc():
    return json.loads(vocab.SIM_VOCAB.read_text())


def test_sim_map_is_rebuilt_from_its_texts(doc, tok):
    assert vocab.build(tok.chat_prompt(t) for t in doc["texts"]) == tuple(doc["ids"]) == vocab.sim_ids()
    assert doc["size"] == vocab.size(vocab.sim_ids()) < 1000


def test_every_eval_instruction_and_rewrite_is_covered(doc, tok):
    texts = set(doc["texts"])
    data = json.loads(language.DATA.read_text())
    cfg = scales.make_config("effvla", "sim")
    n = 0
    for suite, tasks in data["suites"].items():
        for i in range(len(tasks)):
            pool = language.pool(suite, i)
            assert set(pool) <= texts, f"{suite} task {i}: rewrites missing from the sim map"
            enc = prompt.encode_instructions(cfg, pool)
            ids, mask = enc["tokens"], enc["token_mask"]
            assert (ids[mask] != vocab.UNKNOWN).all() and ids.max() < cfg.language.vocab_size
            # Back to Qwen ids: exactly the ChatML prompt, cut to max_text_tokens.
            for text, row, m in zip(pool, ids, mask):
                want = tok.chat_prompt(text)[:cfg.max_text_tokens]
                assert vocab.expand(cfg.token_map, row[m]).tolist() == want
            n += len(pool)
    assert n == 4 * 10 * (1 + 5 * data["pool"])


def test_unknown_ids_and_errors():
    ids = (3, 10, 11, 500)
    assert vocab.compact(ids, [10, 3, 4, 500, 501, 0]).tolist() == [2, 1, 0, 4, 0, 0]
    assert vocab.expand(ids, [0, 1, 4]).tolist() == [-1, 3, 500]
    assert vocab.build([[5, 2], [2, 9]]) == (2, 5, 9)
    assert vocab.compact((), [1, 2]).tolist() == [0, 0]
    with pytest.raises(ValueError, match="compact ids"):
        vocab.expand(ids, [5])
    with pytest.raises(ValueError, match=">= 0"):
        vocab.build([[-1]])


def test_configs_with_a_map(tok):
    sim = scales.make_config("effvla", "sim")
    assert sim.language.vocab_size == vocab.size(sim.token_map)
    full = scales.make_config("effvla", "sim", token_map=None)
    assert full.token_map is None and full.language.vocab_size == 151936
    fast = scales.make_config("fast", "sim")
    off, V, eos = fast.fast_ids()
    assert off == vocab.size(fast.token_map) and eos == off + V == fast.language.vocab_size - 1
    assert scales.make_config("effvla", "l/l/l").token_map is None
    with pytest.raises(ValueError, match="sorted distinct"):
        scales.make_config("effvla", "tiny", token_map=(5, 3))
    with pytest.raises(ValueError, match="needs 601 text ids"):
        scales.make_config("effvla", "tiny", token_map=tuple(range(600)))


def test_map_travels_with_the_checkpoint(tmp_path, tok):
    ids = vocab.build([tok.chat_prompt("pick up the bowl")])
    cfg = scales.make_config("effvla", "tiny", token_map=ids)
    import jax

    params = policy.create(jax.random.PRNGKey(0), cfg)
    path = checkpoint.save(tmp_path / "ck", params, cfg, {"step": 0})
    _, back, _ = checkpoint.load(path)
    assert back.token_map == ids and isinstance(back.token_map, tuple) and hash(back) == hash(cfg)
    enc = prompt.encode_instructions(back, ["pick up the bowl", "pick up the plate"])
    assert (enc["tokens"][0][enc["token_mask"][0]] != 0).all()
    assert (enc["tokens"][1][enc["token_mask"][1]] == 0).any()       # "plate" is outside this map
