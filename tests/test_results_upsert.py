"""results.upsert_rows: one run's rows replaced, every other run's kept, no partial file."""

from __future__ import annotations

import pytest

from forestbench.run.results import upsert_rows


def test_upsert_rows_replaces_only_the_given_runs(tmp_path):
    pd = pytest.importorskip("pandas")

    def rows(run, n):
        return pd.DataFrame({"run_id": [run] * n, "value": [float(k) for k in range(n)]})

    upsert_rows(tmp_path, "per_sequence", rows("a", 2), {"a"})
    upsert_rows(tmp_path, "per_sequence", rows("b", 3), {"b"})
    path = upsert_rows(tmp_path, "per_sequence", rows("a", 1), {"a"})
    df = pd.read_parquet(path)
    assert sorted(df["run_id"]) == ["a", "b", "b", "b"]
    # Listed run ids without new rows are removed too; nothing else is left beside the table.
    upsert_rows(tmp_path, "per_sequence", rows("c", 0), {"a"})
    assert sorted(pd.read_parquet(path)["run_id"]) == ["b", "b", "b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".tables.lock", "per_sequence.parquet"]
    with pytest.raises(ValueError, match="plain name"):
        upsert_rows(tmp_path, "../x", rows("a", 1), {"a"})
