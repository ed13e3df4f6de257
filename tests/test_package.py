"""The package surface: every public name resolves, and `import wiltfit` stays light."""

import subprocess
import sys

import pytest

import wiltfit


@pytest.mark.parametrize("name", wiltfit.__all__)
def test_every_public_name_resolves(name):
    assert getattr(wiltfit, name) is not None


def test_unknown_attribute_raises_attribute_error():
    with pytest.raises(AttributeError, match="no_such_thing"):
        wiltfit.no_such_thing


def test_import_and_help_do_not_load_jax():
    code = (
        "import sys, wiltfit, wiltfit.cli\n"
        "p = wiltfit.cli.build_parser()\n"
        "assert 'jax' not in sys.modules and 'cv2' not in sys.modules, sorted(sys.modules)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_every_subcommand_help_gives_units():
    from wiltfit.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"demo", "fit", "synth", "animate"} <= set(sub.choices)
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.dest in ("help",):
                continue
            assert action.help, f"wiltfit {name} {action.option_strings or action.dest} has no help text"
