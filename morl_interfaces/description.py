"""The press description (``press/description``, a latched ``std_msgs/msg/String``), with no ROS import.

JSON ``{"bhf_levels_kN": [20.0, ...], "n_stages": 5, "node": "/press"}``: the BHF levels the press
accepts, its number of control stages and its fully qualified node name. An agent reads it to check
that its own levels and stages match the press it drives.
"""
from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

from morl_interfaces.facts import N_STAGES
from morl_interfaces.topics import PRESS_DESCRIPTION, MessageError

DESCRIPTION_KEYS = ("bhf_levels_kN", "n_stages", "node")


def press_description(levels_kN: Sequence[float], node: str, n_stages: int = N_STAGES) -> str:
    """The description text of a press offering ``levels_kN`` over ``n_stages`` stages."""
    text = json.dumps({"bhf_levels_kN": [float(level) for level in levels_kN], "n_stages": int(n_stages),
                       "node": str(node)})
    parse_press_description(text)  # what the press sends is what an agent accepts
    return text


def parse_press_description(text: str) -> dict[str, Any]:
    """``{"bhf_levels_kN": [...], "n_stages": int, "node": str}`` from a description text.

    Raises :class:`MessageError` naming what is wrong: not JSON, missing or unknown keys, levels that
    are not positive finite numbers in increasing order, a stage count that is not a positive integer,
    a node name that is not fully qualified.
    """
    where = PRESS_DESCRIPTION
    try:
        data = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise MessageError(f"{where}: not JSON ({exc})") from None
    if not isinstance(data, dict) or sorted(data) != sorted(DESCRIPTION_KEYS):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise MessageError(f"{where}: expected the keys {list(DESCRIPTION_KEYS)}, got {got}")
    levels = data["bhf_levels_kN"]
    if (not isinstance(levels, list) or not levels
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels)
            or not all(math.isfinite(v) and v > 0 for v in levels)
            or any(b <= a for a, b in zip(levels, levels[1:], strict=False))):
        raise MessageError(f"{where}: bhf_levels_kN must be positive finite numbers in increasing order, "
                           f"got {levels!r}")
    stages = data["n_stages"]
    if isinstance(stages, bool) or not isinstance(stages, int) or stages < 1:
        raise MessageError(f"{where}: n_stages must be a positive integer, got {stages!r}")
    node = data["node"]
    if not isinstance(node, str) or not node.startswith("/") or len(node) < 2:
        raise MessageError(f"{where}: node must be a fully qualified node name such as '/press', got {node!r}")
    return {"bhf_levels_kN": [float(v) for v in levels], "n_stages": stages, "node": node}
