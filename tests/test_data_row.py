"""The paper's Data row: our evaluator on QM9's own molecules reproduces what
EDM's released evaluation code gives on the same split (to 0.01 %)."""
from __future__ import annotations

import pytest


def _bench():
    from stomax.data import row

    return row


@pytest.mark.slow
@pytest.mark.parametrize("split", ["test", "valid", "train"])
def test_data_row_matches_edm_code(split):
    bench = _bench()
    row = bench.data_row((split,))[split]
    expected = bench.EDM_CODE[split]
    for key, value in expected.items():
        assert abs(bench.r2(row[key]) - value) <= 0.01 + 1e-9, (key, row[key], value)


def test_data_row_exact_counts_test_split():
    """Exact counts on the test split (13,083 molecules), so any change in the
    evaluator that moves a single molecule is caught quickly."""
    from stomax.data.qm9 import evaluate_split

    m = evaluate_split("test").metrics
    assert (m["n_molecules"], m["n_atoms"]) == (13_083, 235_883)
    assert m["n_stable_atoms"] == 234_336
    assert m["n_stable_molecules"] == 12_457
    assert m["n_valid"] == 12_787
    assert m["n_unique"] == 12_787


def test_row_command_prints_table():
    from click.testing import CliRunner
    from stomax.data.cli import data_group

    r = CliRunner().invoke(data_group, ["row", "--split", "test"])
    assert r.exit_code == 0, r.output
    assert "EDM code test" in r.output and "match to 0.01: yes" in r.output


@pytest.mark.slow
def test_train_smiles_is_edms_reference_form():
    """train_smiles(): whole-molecule SMILES of every training molecule RDKit
    sanitises -- the list EDM pickles as qm9/temp/qm9_smiles.pickle."""
    from stomax.data.qm9 import train_smiles

    smi = train_smiles()  # cached by the train Data-row evaluation above
    assert len(smi) == 97_667
    assert all(isinstance(s, str) and s for s in smi[:1000])
    assert "[H]C([H])([H])[H]" in smi  # methane, GDB 1
