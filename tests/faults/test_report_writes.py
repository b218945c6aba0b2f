"""Issue 30, the same pattern elsewhere: the evaluation report's tables are written atomically
(they were opened in place, so a write cut short left half a table that reads as a whole one)."""

from __future__ import annotations

import pytest

from ocdrive_agents.evaluation.report.tables import _write_csv


def test_a_table_write_that_fails_half_way_leaves_the_old_table(tmp_path):
    path = tmp_path / "table.csv"
    _write_csv([{"evaluation": "old", "value": 1.0}], path)
    old = path.read_text()
    rows = [{"evaluation": "new", "value": 2.0}, {"evaluation": "new", "value": 3.0, "unexpected": 1}]
    with pytest.raises(ValueError, match="unexpected"):        # csv refuses the second row, after the first
        _write_csv(rows, path)
    assert path.read_text() == old and sorted(p.name for p in tmp_path.iterdir()) == ["table.csv"]
