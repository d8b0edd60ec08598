"""The two comparison sections of bench/RESULTS.md (bench/make_results.py) on constructed records: the paper's
numbers (bench/paper.py) beside ours, the record picked per cell, the binomial SE, the latency join."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from test_docs import load_make_results   # tests/ is on the path for its top-level modules

ROOT = Path(__file__).resolve().parents[1]


make_results = load_make_results()
paper = make_results.paper                   # bench/paper.py, as the generator imports it


def write(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def lat(substrate: str, scale: str, ms: float, device: str = "GPU-A", **extra) -> dict:
    return {"substrate": substrate, "scale": scale, "dtype": "bfloat16", "impl": "jax", "batch": 1,
            "mean_ms": ms, "std_ms": 0.1, "params": 1, "device": device, "date": "d", "git_commit": "c", **extra}


def ok(substrate: str, suite: str, p: float, n: int, **extra) -> dict:
    return {"substrate": substrate, "scale": "sim", "suite": suite, "episodes": n, "success_rate": p,
            "train_minutes": 10, "device": "GPU-A", "date": "d", "git_commit": "c", "command": "x", **extra}


def section(text: str, title: str) -> list[str]:
    """The lines of one '## ' section."""
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else None].splitlines()


def row(lines: list[str], *first: str) -> list[str]:
    """The cells of the table row whose first cells are `first`."""
    for line in lines:
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if line.startswith("|") and cells[:len(first)] == list(first):
            return cells
    raise AssertionError(f"no row {first} in:\n" + "\n".join(lines))


# ----------------------------------------------------------------------------- the paper's data

def test_paper_keys_are_our_substrates_and_latency_cells():
    from effvla_jax import policy, scales

    assert paper.SUBSTRATES == policy.SUBSTRATES
    for substrate, scale in paper.CELLS:
        assert substrate in policy.SUBSTRATES and len(scales.parse_scale(scale)) == 3
    assert set(paper.CELLS) <= set(scales.paper_cells())       # `latency --all` times every paper cell
    # A sweep shrinks one module of V/L/A from l.
    assert paper.CELLS[("effvla", "l/l/s")].label == "EffVLA, A = s"
    assert paper.CELLS[("effvla", "l/s/l")].label == "EffVLA, L = s"
    assert paper.CELLS[("effvla", "s/l/l")].label == "EffVLA, V = s"
    assert paper.CELLS[("pi0", "l/s/l")].latency_ms == 76.5
    assert paper.CELLS[("fast", "l/l/l")].latency_ms is None and "5x" in paper.CELLS[("fast", "l/l/l")].note


def test_paper_numbers_match_paper_md():
    md = ROOT.parent / "shared" / "PAPER.md"
    if not md.exists():
        pytest.skip("PAPER.md is not beside this checkout")
    text = md.read_text()
    table = text[text.index("## Headline numbers"):].split("\n## ")[0]
    numbers = set(re.findall(r"\d+\.\d", table))
    for cell in paper.CELLS.values():
        if cell.note == "not reported":                        # from the full text's tab:substrates
            continue
        assert f"{cell.plus_pct:.1f}" in numbers, cell
        assert cell.latency_ms is None or f"{cell.latency_ms:.1f}" in numbers, cell


# ----------------------------------------------------------------------------- latency vs the paper

def test_latency_table_puts_the_paper_beside_our_best_record_per_device(tmp_path: Path):
    write(tmp_path / "latency.jsonl", [
        lat("effvla", "l/l/l", 20.0),                                        # 1: unfused
        lat("effvla", "l/l/l", 15.0, fused=True),                            # 2: best on GPU-A
        lat("prefix", "l/l/l", 5.0, prefix_tokens=560),                      # 3: not the full model
        {**lat("effvla", "l/l/l", 3.0), "dtype": "float32"},                 # 4: not bf16
        {**lat("effvla", "l/l/l", 2.0), "batch": 8},                         # 5: not batch 1
        lat("effvla", "l/l/l", 12.0, device="GPU-B", layout="packed", tag="aot"),  # 6: best on GPU-B
        lat("effvla", "l/l/l", 13.0, device="GPU-B", layout="fused"),        # 7
        lat("effvla", "sim", 1.5),                                           # 8: no paper cell
    ])
    lines = section(make_results.render(tmp_path), "Latency vs the paper")
    header = next(line for line in lines if line.startswith("| paper cell"))
    assert header.endswith("| ours ms, GPU-A | ours ms, GPU-B |")
    assert row(lines, "EffVLA", "effvla", "l/l/l") == [
        "EffVLA", "effvla", "l/l/l", "79.8", "39.2",
        "15.00 jax/fused ([latency.jsonl:2](results/latency.jsonl#L2))",
        "12.00 jax/packed, tag aot ([latency.jsonl:6](results/latency.jsonl#L6))"]
    assert row(lines, "-", "effvla", "sim")[3:] == [
        "-", "-", "1.50 jax/unfused ([latency.jsonl:8](results/latency.jsonl#L8))", "-"]
    rows = [line for line in lines if line.startswith("| ") and not line.startswith("| paper cell")]
    assert len(rows) == len(paper.CELLS) + 1 and rows[-1].startswith("| - | effvla | sim")   # paper rows first


def test_a_paper_cell_without_records_shows_a_dash(tmp_path: Path):
    write(tmp_path / "latency.jsonl", [lat("effvla", "l/l/l", 15.0)])
    lines = section(make_results.render(tmp_path), "Latency vs the paper")
    assert row(lines, "OFT (MLP)", "oft", "l/l/l") == ["OFT (MLP)", "oft", "l/l/l", "79.0", "40.1", "-"]
    assert row(lines, "FAST", "fast", "l/l/l")[3:] == ["57.7", "~5x EffVLA", "-"]


def test_no_latency_records_still_lists_the_paper(tmp_path: Path):
    lines = section(make_results.render(tmp_path), "Latency vs the paper")
    assert row(lines, "EffVLA, V = s", "effvla", "s/l/l")[3:] == ["76.4", "36.4", "-"]


# ----------------------------------------------------------------------------- substrates at sim scale

def test_binomial_se():
    assert math.isclose(100 * make_results.binomial_se(0.5, 500), 2.236, abs_tol=1e-3)
    assert make_results.binomial_se(1.0, 50) == 0.0


def test_substrate_table_computes_se_pools_plus_and_joins_latency(tmp_path: Path):
    write(tmp_path / "policy_success.jsonl", [
        ok("effvla", "libero_spatial", 0.5, 500),                            # 1
        ok("effvla", "libero_object", 0.6, 250),                             # 2: pooled with 3
        ok("effvla", "libero_object", 0.8, 250),                             # 3
        ok("effvla", "plus:libero_spatial", 0.4, 300),                       # 4: a LIBERO-Plus grid
        ok("effvla", "libero_object", 0.2, 100, axis="camera", level=1),     # 5: a cell of plus:libero_object
        ok("oft", "libero_spatial", 0.9, 100, device="GPU-C", train_steps=2000),   # 6
        ok("pi0", "libero_spatial", None, 100),                              # 7: no rate: skipped
        ok("effvla", "libero_spatial", 0.9, 100, data="expert:libero_spatial"),  # 8: other data, own row
    ])
    write(tmp_path / "latency.jsonl", [
        lat("effvla", "sim", 3.0, device="GPU-B"),                           # 1: faster, other device
        lat("effvla", "sim", 4.0),                                           # 2: the success records' device
        lat("oft", "sim", 2.5, device="GPU-B"),                              # 3: oft only measured elsewhere
    ])
    lines = section(make_results.render(tmp_path), "Substrates at `sim` scale")
    header = next(line for line in lines if line.startswith("| substrate"))
    assert header == ("| substrate | scale | data | libero_spatial % | libero_object % | plus:libero_spatial % | "
                      "plus:libero_object % | LIBERO-Plus pooled % | latency ms | train min | train steps | "
                      "seeds | paper LIBERO-Plus % (l/l/l) | records |")
    eff = row(lines, "effvla", "sim", "-")
    assert eff[3] == "50.0 ± 2.24 (500)"                                    # sqrt(.25 / 500) = 2.24 points
    assert eff[4] == f"70.0 ± {100 * math.sqrt(0.21 / 500):.2f} (500)"      # episode-weighted pool
    assert eff[5:7] == ["40.0 ± 2.83 (300)", "20.0 ± 4.00 (100)"]
    assert eff[7] == f"35.0 ± {100 * math.sqrt(0.35 * 0.65 / 400):.2f} (400)"   # (120 + 20) / 400
    assert eff[8] == "4.00 ([latency.jsonl:2](results/latency.jsonl#L2))"  # same device beats faster elsewhere
    assert eff[9:] == ["10", "-", "-", "79.8", "[policy_success.jsonl:1-5](results/policy_success.jsonl#L1-L5)"]
    oft = row(lines, "oft", "sim", "-")
    assert oft[3:5] == ["90.0 ± 3.00 (100)", "-"]
    assert oft[8] == "2.50 ([latency.jsonl:3](results/latency.jsonl#L3)) on GPU-B"
    assert oft[10:] == ["2000", "-", "79.0", "[policy_success.jsonl:6](results/policy_success.jsonl#L6)"]
    other = row(lines, "effvla", "sim", "expert:libero_spatial")              # not pooled with the first row
    assert other[3] == "90.0 ± 3.00 (100)" and other[-1].startswith("[policy_success.jsonl:8]")
    assert not any(line.startswith("| pi0") for line in lines)


def test_a_grid_given_twice_is_an_error(tmp_path: Path):
    write(tmp_path / "policy_success.jsonl", [ok("effvla", "plus:libero_spatial", 0.4, 300),
                                              ok("effvla", "libero_spatial", 0.2, 70, axis="camera")])
    with pytest.raises(SystemExit, match="count twice"):
        make_results.render(tmp_path)


def test_no_policy_success_file_is_one_line(tmp_path: Path):
    write(tmp_path / "latency.jsonl", [lat("effvla", "sim", 1.0)])
    lines = [line for line in section(make_results.render(tmp_path), "Substrates at `sim` scale") if line.strip()]
    assert len(lines) == 2 and lines[1].startswith("No `policy_success.jsonl` yet")


def test_readme_block_shows_the_comparison_data_rows_only(tmp_path: Path):
    data = make_results.COMPARISON_DATA
    write(tmp_path / "policy_success.jsonl", [
        ok("effvla", "libero_spatial", 0.86, 500, data=data, train_steps=18700),
        ok("effvla", "libero_object", 0.972, 500, data=data, train_steps=18700),
        ok("effvla", "plus:libero_spatial", 0.4, 2450, data=data, train_steps=18700),
        ok("effvla", "plus:libero_object", 0.6, 2450, data=data, train_steps=18700),
        ok("oft", "libero_spatial", 0.5, 500, data=data, train_steps=13830),
        ok("effvla", "libero_spatial", 0.7, 500, data="expert:libero_spatial"),     # other data: RESULTS.md only
    ])
    write(tmp_path / "latency.jsonl", [lat("effvla", "sim", 2.49), lat("effvla", "sim", 3.1, device="GPU-B")])
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{make_results.README_BEGIN}\nstale\n{make_results.README_END}\n\nafter\n")
    text = make_results.render_readme(tmp_path, readme)
    assert text.startswith("# x\n\n") and text.endswith(f"{make_results.README_END}\n\nafter\n") and "stale" not in text
    lines = [line for line in text.splitlines() if line.startswith("| ")]
    assert [line.split(" | ")[0] for line in lines[1:]] == ["| oft", "| effvla"]        # the paper's order
    eff = lines[2].strip("| ").split(" | ")
    assert lines[0].split(" | ")[3:5] == ["LIBERO-Plus spatial %", "LIBERO-Plus object %"]   # a column per grid
    assert eff == ["effvla", "86.0 ± 1.6", "97.2 ± 0.7", "40.0 ± 1.0", "60.0 ± 1.0", "18700", "2.49", "79.8 / 39.2"]
    oft = lines[1].strip("| ").split(" | ")
    assert oft[1:7] == ["50.0 ± 2.2", "-", "-", "-", "13830", "-"] and oft[7] == "79.0 / 40.1"
    assert make_results.update_readme(text, "T").count(make_results.README_BEGIN) == 1
    with pytest.raises(SystemExit, match="needs exactly one"):
        make_results.update_readme("no markers\n", "T")


def test_readme_block_adds_the_reference_protocol_column_once_a_row_has_one(tmp_path: Path):
    data = make_results.COMPARISON_DATA
    write(tmp_path / "policy_success.jsonl", [
        ok("effvla", "libero_spatial", 0.86, 500, data=data, train_steps=18700),
        ok("effvla", "libero-plus", 0.5, 2402, data=data, train_steps=18700, protocol="libero-plus",
           ref_suites=["libero_spatial"]),
        ok("effvla", "libero-plus", 0.7, 2518, data=data, train_steps=18700, protocol="libero-plus",
           ref_suites=["libero_object"]),
        ok("oft", "libero_spatial", 0.5, 500, data=data, train_steps=18700),
    ])
    readme = tmp_path / "README.md"
    readme.write_text(f"{make_results.README_BEGIN}\n{make_results.README_END}\n")
    lines = [line for line in make_results.render_readme(tmp_path, readme).splitlines() if line.startswith("| ")]
    assert lines[0].split(" | ")[3:5] == ["LIBERO-Plus spatial %", "LIBERO-Plus ref. protocol %"]
    eff = lines[2].strip("| ").split(" | ")
    p = (0.5 * 2402 + 0.7 * 2518) / 4920                                 # weighted by task count, as the reference
    assert eff[:5] == ["effvla", "86.0 ± 1.6", "-", "-", f"{100 * p:.1f} ± {100 * math.sqrt(p * (1 - p) / 4920):.1f} "
                                                         "(object, spatial)"]
    assert lines[1].strip("| ").split(" | ")[4] == "-"                   # oft: no reference run
    # and RESULTS.md's full table gives it a column of its own, outside the bands protocol's pooled one
    full = section(make_results.render(tmp_path), "Substrates at `sim` scale")
    header = next(line for line in full if line.startswith("| substrate"))
    assert "| libero-plus % | latency ms |" in header and "LIBERO-Plus pooled" not in header


def test_seeds_are_listed_per_row_and_the_readme_shows_them_once_a_row_pools_two(tmp_path: Path):
    data = make_results.COMPARISON_DATA
    old_style = {"train_command": "python train.py --substrate effvla --seed 1 --steps 5"}   # no `seed` field
    write(tmp_path / "policy_success.jsonl", [
        ok("effvla", "libero_spatial", 0.8, 500, data=data, train_steps=18700, seed=0),
        ok("effvla", "libero_spatial", 0.9, 500, data=data, train_steps=18700, **old_style),
        ok("oft", "libero_spatial", 0.5, 500, data=data, train_steps=18700, train_command="python train.py"),
    ])
    full = section(make_results.render(tmp_path), "Substrates at `sim` scale")
    header = next(line for line in full if line.startswith("| substrate")).strip("| ").split(" | ")
    rows = {line.split(" | ")[0].strip("| "): line.strip("| ").split(" | ") for line in full
            if line.startswith("| effvla") or line.startswith("| oft")}
    col = header.index("seeds")
    assert rows["effvla"][col] == "0, 1" and rows["oft"][col] == "0"         # train.py's default seed
    assert rows["effvla"][header.index("libero_spatial %")] == "85.0 ± 1.13 (1000)"  # pooled over both seeds
    readme = tmp_path / "README.md"
    readme.write_text(f"{make_results.README_BEGIN}\n{make_results.README_END}\n")
    lines = [line for line in make_results.render_readme(tmp_path, readme).splitlines() if line.startswith("| ")]
    assert "seeds" in lines[0].split(" | ")
    assert make_results.record_seed({"command": "x"}) is None


def test_readme_block_is_what_the_records_give():
    assert (make_results.README_PATH.read_text() == make_results.render_readme()), "run python bench/make_results.py"


# ----------------------------------------------------------------------------- the paper's contrasts

def test_contrasts_read_each_pair_on_the_grids_both_have(tmp_path: Path):
    from effvla_jax import policy

    assert make_results.contrasts.VLM_INIT == policy.VLM_INIT
    data = make_results.COMPARISON_DATA
    bb = {}
    write(tmp_path / "policy_success.jsonl", [
        # effvla - oft_tf (paper +7.1): ours +10 on plus:libero_spatial, the only grid both have -> holds
        ok("effvla", "plus:libero_spatial", 0.60, 2450, data=data, train_steps=100, **bb),
        ok("effvla", "plus:libero_object", 0.10, 2450, data=data, train_steps=100, **bb),
        ok("effvla", "libero_spatial", 0.9, 500, data=data, train_steps=100, **bb),
        ok("oft_tf", "plus:libero_spatial", 0.50, 2450, data=data, train_steps=100),
        # effvla - oft (paper +0.8, within its noise): no common grid -> the unperturbed suite, -1 point
        ok("oft", "libero_spatial", 0.91, 500, data=data, train_steps=90),
        # pi0 - oft_tf (paper +4.7): ours -10 -> reversed
        ok("pi0", "plus:libero_spatial", 0.40, 2450, data=data, train_steps=100),
        # effvla_r4 - effvla (paper -0.2): ours on plus:libero_spatial, far beyond 2 SE
        ok("effvla_r4", "plus:libero_spatial", 0.80, 2450, data=data, train_steps=100),
        ok("oft_tf_r4", "plus:libero_spatial", 0.9, 2450, data="expert:libero_spatial"),   # other data: ignored
    ])
    lines = section(make_results.render(tmp_path), "The paper's contrasts at `sim`")
    r = row(lines, "effvla - oft_tf")
    assert r[2:] == ["+7.1", "+10.0 ± 1.4", "plus:libero_spatial", "100 / 100",
                     "holds; VLM-init from an untrained LM"]
    r = row(lines, "effvla - oft")
    assert r[3:5] == ["-1.0 ± 1.9", "libero_spatial"]
    assert r[6] == "both within noise; unequal steps; VLM-init from an untrained LM"
    assert row(lines, "pi0 - oft_tf")[6] == "reversed"
    assert row(lines, "effvla_r4 - effvla")[6] == ("ours differ; the paper's within its noise; "
                                                   "VLM-init from an untrained LM")
    assert row(lines, "oft_tf_r4 - oft_tf")[3:] == ["-", "-", "-", "not measured yet"]
    assert row(lines, "effvla - fast")[6] == "not measured yet"


def test_contrast_reading_thresholds():
    c = make_results.contrasts
    assert c.reading(7.1, (3.0, 1.4, ["s"])) == "holds"           # 3.0 >= 2 x 1.4
    assert c.reading(7.1, (2.7, 1.4, ["s"])) == "not seen (ours within 2 SE)"
    assert c.reading(-7.1, (3.0, 1.4, ["s"])) == "reversed"
    assert c.reading(3.9, (3.0, 1.4, ["s"])) == "ours differ; the paper's within its noise"   # 3.9 < 2 sqrt2 1.4
    assert c.reading(None, None) == "not measured yet"


def test_a_backbone_setting_is_its_own_row_and_contrast_table(tmp_path: Path):
    data = make_results.COMPARISON_DATA
    bb = {"substrate": "oft", "data": "expert:libero_goal", "step": 18700, "path": "/tmp/x"}
    write(tmp_path / "policy_success.jsonl", [
        ok("effvla", "plus:libero_spatial", 0.40, 2450, data=data, train_steps=100),
        ok("effvla", "plus:libero_spatial", 0.60, 2450, data=data, train_steps=100, backbone=bb),
        ok("oft_tf", "plus:libero_spatial", 0.50, 2450, data=data, train_steps=100, backbone=bb),
    ])
    text = make_results.render(tmp_path)
    setting = f"{data}; backbone oft on expert:libero_goal, step 18700"
    subs = section(text, "Substrates at `sim` scale")
    assert row(subs, "effvla", "sim", data)[3].startswith("40.0 ± ")          # never pooled with the backbone run
    assert row(subs, "effvla", "sim", setting)[3].startswith("60.0 ± ")
    plain = section(text, "The paper's contrasts at `sim`\n")
    assert row(plain, "effvla - oft_tf")[6] == "not measured yet"             # no oft_tf from scratch
    with_bb = section(text, "The paper's contrasts at `sim` (backbone oft on expert:libero_goal, step 18700)")
    assert row(with_bb, "effvla - oft_tf")[2:] == ["+7.1", "+10.0 ± 1.4", "plus:libero_spatial", "100 / 100", "holds"]
