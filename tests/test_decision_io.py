"""The decision's io block is one table: every slot has its constant, every constant its slot."""

import re
from pathlib import Path

import pytest

from rtctl.runtime import decision_io as dio


def test_every_slot_of_the_table_has_its_constant_at_its_offset():
    for offset, name in enumerate(dio.IO_NAMES):
        assert getattr(dio, name.upper()) == offset, name
    assert len(set(dio.IO_NAMES)) == dio.IO_SIZE  # no slot declared twice


def test_no_constant_names_a_slot_the_table_does_not_have():
    # every io_slot("...") the module calls is a slot of the table (else importing it fails),
    # and the table has no slot without its constant
    source = Path(dio.__file__).read_text()
    assigned = set(re.findall(r'io_slot\("(\w+)"\)', source))
    assert assigned == set(dio.IO_NAMES)


def test_an_unknown_slot_is_named_in_the_error():
    with pytest.raises(KeyError, match="no slot 'speed'"):
        dio.io_slot("speed")


def test_the_compiled_decision_and_the_loop_read_the_one_table():
    # neither side keeps its own copy of a slot: the template and cycle_decision import them
    template = Path(dio.__file__).with_name("cycle_decision_template.py").read_text()
    decision = Path(dio.__file__).with_name("cycle_decision.py").read_text()
    for text in (template, decision):
        assert "= range(" not in text
    assert "from rtctl.runtime.decision_io import" in template
