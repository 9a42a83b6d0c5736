"""LLARVA's instruction and answer text, parsed and written by the Rust grammar
(``llarva-prompt``): the same text round-trips in both languages.

>>> from llarva import prompt
>>> answer = prompt.parse_response("The trajectory: [[10, 20], [30, 40]]. The next action step: [0.1, 0.2]")
>>> answer["trace"]
[{'x': 10, 'y': 20}, {'x': 30, 'y': 40}]
>>> prompt.format_response(answer)
'The trajectory: [[10, 20], [30, 40]]. The next action step: [0.1, 0.2]'
"""

from __future__ import annotations

import json
from typing import Any

from . import _native

__all__ = ["parse_instruction", "format_instruction", "parse_response", "format_response", "control_text"]


def parse_instruction(text: str) -> dict:
    """An instruction's text as a dict: ``robot``, ``control``, ``task``, ``history``
    (a list of states), ``horizon`` (n, or None) and ``ask_trace``."""
    return json.loads(_native.parse_instruction(text))


def format_instruction(instruction: dict) -> str:
    """A dict as :func:`parse_instruction` returns it, written as text."""
    return _native.format_instruction(json.dumps(instruction))


def parse_response(text: str) -> dict:
    """An answer's text as a dict: ``trace`` (a list of ``{"x", "y"}`` or None) and
    ``actions`` (a list of lists)."""
    return json.loads(_native.parse_response(text))


def format_response(response: dict) -> str:
    """A dict as :func:`parse_response` returns it, written as text."""
    return _native.format_response(json.dumps(response))


def control_text(control: Any) -> str:
    """The words of a parsed instruction's ``control`` field ("joint velocity", ...)."""
    if not isinstance(control, str):
        raise ValueError(f"not a control mode: {control!r}")
    return control
