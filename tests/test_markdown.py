"""The one Markdown table writer: header, rule, rows; a '|' inside a cell does not split it."""

import pytest

from dcmotion.io.markdown import markdown_table


def test_a_table_has_a_header_a_rule_and_one_line_per_row():
    assert markdown_table(["Method", "FID"], [["Real", "0.002"], ["z | text", 1.5]]) == [
        "| Method | FID |",
        "| --- | --- |",
        "| Real | 0.002 |",
        "| z \\| text | 1.5 |",
    ]


def test_a_row_with_the_wrong_number_of_cells_is_refused():
    with pytest.raises(ValueError, match="a table row has 1 cells for 2 columns"):
        markdown_table(["a", "b"], [["only one"]])
