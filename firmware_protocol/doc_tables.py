"""Markdown signal tables for docs/protocol.md, generated from rig.dbc.

The tables in the document are pasted from this output and a test checks
they still match, so the document cannot drift from the DBC. Print them with::

    python -m firmware_protocol.doc_tables
"""

from __future__ import annotations

from cantools.database.can import Message as DbcMessage, Signal

from .dbc import DATABASE


def _number(value: float) -> str:
    return f"{value:.10g}"


def _type(signal: Signal) -> str:
    return f"{'i' if signal.is_signed else 'u'}{signal.length}"


def _meaning(signal: Signal) -> str:
    text = (signal.comment or "").replace("|", "/")
    if signal.choices:
        values = ", ".join(f"{value} {name}" for value, name in signal.choices.items())
        text = f"{text} Values: {values}." if text else f"Values: {values}."
    return text


def signal_table(message: DbcMessage) -> str:
    """The markdown table of one message's signals, in bit order."""
    rows = [
        "| signal | bits | type | unit | scale | range | meaning |",
        "|---|---|---|---|---|---|---|",
    ]
    for signal in sorted(message.signals, key=lambda s: s.start):
        rows.append(
            f"| `{signal.name}` | {signal.start}-{signal.start + signal.length - 1} | {_type(signal)} "
            f"| {signal.unit or '-'} | {_number(signal.scale)} "
            f"| {_number(signal.minimum)} .. {_number(signal.maximum)} | {_meaning(signal)} |"
        )
    return "\n".join(rows)


def all_signal_tables() -> dict[str, str]:
    """Signal table of every message, keyed by DBC message name."""
    return {message.name: signal_table(message) for message in DATABASE.messages}


if __name__ == "__main__":
    for name, table in all_signal_tables().items():
        print(f"### {name}\n\n{table}\n")
