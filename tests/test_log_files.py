"""sb3_latent.data.log_files: a CSV log read by pandas into typed columns, a ragged row an error naming its line."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_latent.data.errors import DatasetError
from sb3_latent.data.log_files import read_table


def _csv(tmp_path, text):
    path = tmp_path / "log.csv"
    path.write_text(text)
    return path


def test_csv_columns_are_numbers_flags_or_labels(tmp_path):
    table = read_table(_csv(tmp_path, "obs_0, done ,run\n1.5,true,ep-a\n-2,False,ep-b\n"))
    assert list(table) == ["obs_0", "done", "run"]  # names stripped
    np.testing.assert_array_equal(table["obs_0"], [1.5, -2.0])
    assert table["obs_0"].dtype == np.float64 and table["done"].dtype == bool
    np.testing.assert_array_equal(table["done"], [True, False])
    assert table["run"].tolist() == ["ep-a", "ep-b"]
    assert read_table(_csv(tmp_path, "a,b\n"))["a"].shape == (0,)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("a,b,c\n1,2,3\n4,5\n7,8,9\n", r"log.csv: line 3 has 2 fields, the header 3\."),
        ("a,b,c\n1,2,3\n4,5,6\n7,8,9,10\n", r"log.csv: line 4 has 4 fields, the header 3\."),
        ("", r"empty CSV; the first row must name the columns"),
    ],
)
def test_a_ragged_or_empty_csv_is_an_error_naming_the_line(tmp_path, text, match):
    with pytest.raises(DatasetError, match=match):
        read_table(_csv(tmp_path, text))
