"""Issue 19 item 5: every count the README states is one a fresh machine reproduces, or a
range measured over machines' rounding. The model-based rows of Table 1 (MPC, ILC-QP,
ILC-LQR) are deterministic to 1e-9 and are checked against a fresh run; the model-free
counts move with rounding (the BB step amplifies it), and the README states them as the
ranges docs/figures/reproducibility.py measured, which these tests hold it to. Table 1 is in
README.md; the model-free step table and the sweep's counts are on the docs/ pages that hold
them now (``page_with`` finds them)."""

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ilctrack.cli.app import app
from tests.conftest import page_with

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
MEASURED = json.loads((ROOT / "docs/figures/reproducibility.json").read_text())["measured"]


def table1_rows() -> dict[str, list[str]]:
    """The README's "Table 1, measured": controller label -> its cells."""
    block = README.split("**Table 1, measured**")[1].split("\n\n")[1]
    rows = [line.strip("|").split("|") for line in block.splitlines()[2:]]
    return {cells[0].strip(): [c.strip() for c in cells] for cells in rows}


def measured_range(run: str, figure: str) -> tuple[int, int]:
    values = [
        case[figure] for threads in MEASURED.values() for case in threads["runs"][run].values()
    ]
    return min(values), max(values)


@pytest.mark.slow
def test_table1_model_based_rows_are_what_a_fresh_compare_gives(tmp_path):
    configs = [str(ROOT / "configs" / f"{k}.yaml") for k in ("mpc", "ilc_qp", "ilc_lqr")]
    result = CliRunner().invoke(
        app, ["compare", *configs, "--json", "-q", "--results-dir", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    readme = table1_rows()
    for row in json.loads(result.stdout)["rows"]:
        cells = readme[row["controller"]]
        assert cells[3] == row["convergence"]
        assert cells[4] == f"{row['final_error']:.2g}"
        assert cells[5] == str(row["plant_trials"])


def test_table1_model_free_row_states_the_measured_range():
    cells = table1_rows()["ILC-MF"]
    low, high = measured_range("ilc_mf", "iterations")
    assert f"{low} to {high} iterations" in cells[3]
    low, high = measured_range("ilc_mf", "plant_trials")
    assert f"{low} to {high}" in cells[5]


def test_model_based_runs_did_not_move_with_threads_or_one_ulp():
    # the claim the README makes about ILC-QP, ILC-LQR and MPC: the same path to 1e-9
    for run in ("ilc_qp", "ilc_lqr", "mpc"):
        cases = [c for t in MEASURED.values() for c in t["runs"][run].values()]
        first = cases[0]["error_history"]
        for case in cases:
            assert len(case["error_history"]) == len(first)
            for a, b in zip(case["error_history"], first, strict=True):
                assert a == pytest.approx(b, rel=1e-9)


def test_safeguarded_and_sweep_counts_in_the_readme_are_the_measured_ranges():
    steps = page_with("| `bb_safeguarded` |")  # docs/real-conditions.md
    low, high = measured_range("ilc_mf_safeguarded", "plant_trials")
    assert re.search(rf"`bb_safeguarded` \| \d+ here, {low} to {high} \|", steps)
    low, high = measured_range("ilc_mf", "plant_trials")
    assert re.search(rf"`bb` \| \d+ here, {low} to {high} \|", steps)
    converged = [
        sweep["statuses"].get("converged", 0)
        for threads in MEASURED.values()
        for sweep in threads["sweep"].values()
    ]
    low, high = min(converged), max(converged)
    text = f"{low} to {high}" if low != high else str(low)
    sweeps = page_with("`ilctrack sweep` asks where learning works")  # docs/sweeps.md
    assert f"yet it converged at {text} of them" in " ".join(sweeps.split())
