"""Write effvla_jax/data/sim_vocab.json: the `sim` scale's token map (effvla_jax/vocab.py).

    python tools/make_sim_vocab.py [--out effvla_jax/data/sim_vocab.json]

Texts: the instructions of LIBERO's five suites (spatial, object, goal, 10, 90: read from the LIBERO
benchmark package) and every LIBERO-Plus language rewrite of perturbations/data/language.json. Each is
tokenised as the policy sees it (Qwen2.5 ChatML with the default system turn), and the map keeps every
id used. The texts are stored beside the ids, so the test can rebuild the map from the file alone.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from effvla_jax import vocab  # noqa: E402
from effvla_jax.tokenizer import QwenTokenizer  # noqa: E402

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


def libero_instructions() -> list[str]:
    from libero.libero import benchmark

    bench = benchmark.get_benchmark_dict()
    out = []
    for s in SUITES:
        b = bench[s]()
        out += [b.get_task(i).language for i in range(b.n_tasks)]
    return out


def rewrite_texts() -> list[str]:
    from perturbations import language

    doc = json.loads(language.DATA.read_text())
    return [t for tasks in doc["suites"].values() for task in tasks
            for t in [task["original"], *[s for lv in task["levels"].values() for s in lv]]]


def texts_ids(texts: list[str]) -> tuple[int, ...]:
    tok = QwenTokenizer.load()
    return vocab.build(tok.chat_prompt(t) for t in texts)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=str(vocab.SIM_VOCAB))
    a = p.parse_args(argv)
    texts = sorted(set(libero_instructions()) | set(rewrite_texts()))
    ids = texts_ids(texts)
    doc = {"about": "Qwen2.5 ids kept by the sim scale (effvla_jax/vocab.py): compact id i + 1 = ids[i], "
                    "0 = any other id. Built by tools/make_sim_vocab.py from the texts below, each tokenised "
                    "as effvla_jax.prompt.encode_instructions does (ChatML, default system turn).",
           "suites": list(SUITES), "rewrites": "perturbations/data/language.json",
           "size": vocab.size(ids), "ids": list(ids), "texts": texts}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=0) + "\n")
    print(f"{len(texts)} texts -> {len(ids)} ids (vocab {vocab.size(ids)}) -> {a.out}")
    return doc


if __name__ == "__main__":
    main()
