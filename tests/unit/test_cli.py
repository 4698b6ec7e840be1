"""Console-script dispatch: every listed subcommand resolves to a module with main()."""

import importlib

import pytest

import sim.bench.cli
import sim.cli
import visavoid.bench.cli
import visavoid.cli
from mavlink_bridge.cli import dispatch

TABLES = [
    ("visavoid-sim", sim.cli.COMMANDS),
    ("visavoid-sim bench", sim.bench.cli.PARTS),
    ("visavoid", visavoid.cli.COMMANDS),
    ("visavoid bench", visavoid.bench.cli.PARTS),
]


@pytest.mark.parametrize(("prog", "table"), TABLES, ids=[t[0] for t in TABLES])
def test_every_entry_has_a_main(prog, table):
    for name, (module, helptext) in table.items():
        mod = importlib.import_module(module)
        assert callable(getattr(mod, "main", None)), f"{prog} {name}: {module} has no main()"
        assert helptext, f"{prog} {name}: no help text"


@pytest.mark.parametrize(("prog", "table"), TABLES, ids=[t[0] for t in TABLES])
def test_unknown_name_lists_the_table_and_exits_2(prog, table, capsys):
    assert dispatch(prog, table, ["no-such-thing"]) == 2
    out = capsys.readouterr().out
    assert f"usage: {prog}" in out and all(name in out for name in table)
    assert dispatch(prog, table, ["--help"]) == 0
    assert dispatch(prog, table, []) == 2
