"""The published experiment tables were produced by the code in this checkout.

Each ``experiments/results/*.md`` records the digest of the code that computed it
(:func:`experiments.common.code_digest`: the syntax trees of ``jaxloc/`` without docstrings);
a table made by other code fails here with the command that regenerates it.
"""

import re
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import common  # noqa: E402

TABLES = sorted((EXPERIMENTS / "results").glob("*.md"))


def test_digest_ignores_docstrings_and_comments_but_not_code(tmp_path, monkeypatch):
    import ast

    a = ast.parse('def f(x):\n    """doc"""\n    return x + 1  # one\n')
    b = ast.parse('def f(x):\n    """other doc"""\n\n    return x + 1\n')
    c = ast.parse('def f(x):\n    """doc"""\n    return x + 2\n')
    d = ast.parse('def f(x: "Float[Array, \'n\']") -> int:\n    return x + 1\n')
    dump = lambda t: ast.dump(common._strip_docstrings(t), annotate_fields=False)  # noqa: E731
    assert dump(a) == dump(b) == dump(d)
    assert dump(a) != dump(c)
    assert re.fullmatch(r"[0-9a-f]{16}", common.code_digest())


@pytest.mark.parametrize("table", TABLES, ids=[t.stem for t in TABLES])
def test_table_was_made_by_this_code(table):
    text = table.read_text()
    found = re.search(re.escape(common.DIGEST_MARK) + r" `([0-9a-f]{16})`", text)
    command = re.search(r"Produced by `([^`]+)`", text)
    rerun = command.group(1) if command else f"python experiments/{table.stem}.py"
    assert found, f"{table.name} records no code digest; rerun `{rerun}`"
    assert found.group(1) == common.code_digest(), (
        f"{table.name} was produced by other code (digest {found.group(1)}, this checkout "
        f"{common.code_digest()}); rerun `{rerun}`")
