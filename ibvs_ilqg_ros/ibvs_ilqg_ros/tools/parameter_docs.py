"""The parameter tables of msg_conventions.md, written from the parameter tables in the code.

Each node's table stands between two markers (``<!-- controller_node parameters: ... -->`` and
``<!-- end of controller_node parameters -->``); ``scripts/write_parameter_docs.py`` rewrites
them and ``tests/test_parameter_table.py`` checks that the file is up to date.
"""

from __future__ import annotations

from ibvs_ilqg_ros.common.parameters import markdown_table
from ibvs_ilqg_ros.core import controller_params


def tables() -> dict[str, str]:
    """Node name -> its Markdown table."""
    return {'controller_node': markdown_table(controller_params.PARAMS)}


def begin_marker(node: str) -> str:
    return f'<!-- {node} parameters: written by scripts/write_parameter_docs.py -->\n'


def end_marker(node: str) -> str:
    return f'<!-- end of {node} parameters -->'


def written(text: str) -> str:
    """``text`` (msg_conventions.md) with every node's block replaced by its table."""
    for node, table in tables().items():
        a = text.index(begin_marker(node)) + len(begin_marker(node))
        b = text.index(end_marker(node))
        text = text[:a] + table + text[b:]
    return text
