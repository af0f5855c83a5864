"""make results (recognizer.results): the README's CAD-60 table is the one written from docs/results.json."""

import json
from pathlib import Path

import pytest

from recognizer import results

ROOT = Path(__file__).resolve().parent.parent


def test_replace_block():
    text = f"a\n{results.BEGIN}\nold\n{results.END}\nb"
    assert results.replace_block(text, "new") == f"a\n{results.BEGIN}\nnew\n{results.END}\nb"
    for bad in ("no markers", f"{results.END} {results.BEGIN}", f"{results.BEGIN}{results.BEGIN}{results.END}"):
        with pytest.raises(ValueError, match="needs exactly one"):
            results.replace_block(bad, "x")


def _figures(p=90.0, r=80.0):
    seed = {"overall": {"precision": 78.06, "recall": 75.26}, "train_examples_mean": 630.3}
    return {row.key: {0: {"precision": p, "recall": r, "train_examples_mean": 598.8, "seed_figures": seed}}
            for row in results.ROWS}


def test_table_rows_and_bold_rule():
    table = results.table_markdown(_figures())
    lines = table.splitlines()
    assert len(lines) == 2 + len(results.ROWS)
    assert "| II | DE forest, unknown < 0.45 (seed) | **90.00 / 80.00** | 78.06 / 75.26 (DRF) | 598.8 (630.3) |" in lines
    low = results.table_markdown(_figures(p=70.0))
    assert "**" not in low                        # bold only where both figures beat the seed's


def test_readme_table_is_the_one_written_from_results_json():
    figures_file = ROOT / "docs" / "results.json"
    if not figures_file.is_file():
        pytest.skip("docs/results.json not written yet (make results)")
    data = json.loads(figures_file.read_text())
    figures = {k: {int(s): v for s, v in runs.items()} for k, runs in data["figures"].items()}
    readme = (ROOT / "README.md").read_text()
    block = readme.split(results.BEGIN, 1)[1].split(results.END, 1)[0].strip()
    assert block == results.table_markdown(figures)
    sweep = readme.split(results.SWEEP_BEGIN, 1)[1].split(results.SWEEP_END, 1)[0].strip()
    assert sweep == results.sweep_markdown(figures)
    assert all(len(figures[k]) >= 2 for k in results.SWEEP)
