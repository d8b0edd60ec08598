"""Instructions as the model reads them: Qwen2.5 ChatML prompt tokens (`QwenTokenizer.chat_prompt`), through
cfg.token_map where the model has a reduced vocabulary (effvla_jax/vocab.py), right-padded / cut to
cfg.max_text_tokens. Training (effvla_jax.train_data) and the evaluation adapter
(mjx_tasks.eval.effvla_policy) both encode with `encode_instructions`, so they feed the policy alike.
"""
from __future__ import annotations

import functools

import numpy as np

from effvla_jax import policy as policy_lib
from effvla_jax import vocab as vocab_lib
from effvla_jax.tokenizer import QwenTokenizer


@functools.lru_cache(maxsize=1)
def _tokenizer():
    return QwenTokenizer.load()


def encode_instructions(cfg: policy_lib.PolicyConfig, instructions: list[str]) -> dict[str, np.ndarray]:
    """[N] instructions -> {"tokens": int32 [N, T], "token_mask": bool [N, T]}, T = cfg.max_text_tokens."""
    tok = _tokenizer()
    T, vocab = cfg.max_text_tokens, cfg.language.vocab_size
    ids = np.zeros((len(instructions), T), np.int32)
    mask = np.zeros((len(instructions), T), bool)
    for i, text in enumerate(instructions):
        t = tok.chat_prompt(text)[:T]
        if cfg.token_map is not None:
            # A reduced vocabulary (effvla_jax.vocab, e.g. the sim scale's): Qwen ids -> compact ids.
            t = vocab_lib.compact(cfg.token_map, t).tolist()
        elif vocab < len(tok):
            # Test-sized models (scales.py `tiny`) have a toy vocabulary; fold ids into it.
            t = [x % vocab for x in t]
        ids[i, :len(t)], mask[i, :len(t)] = t, True
    return {"tokens": ids, "token_mask": mask}
