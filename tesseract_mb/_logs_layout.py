"""Which column of a transitions file holds which canonical role (state, action_<i>, ...).

`_layout` resolves a file's header and the user's column mapping to one `_Col` (role, name,
position) per role, raising a `TransitionFileError` for a missing, duplicate or doubly-read
column. Used by `tesseract_mb.logs` and by its table readers and checks.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from .exceptions import TransitionFileError

_REQUIRED = ("state", "reward", "next_state")
_OPTIONAL = ("episode", "behaviour_prob")
_FLOAT_ROLES = ("reward", "behaviour_prob")
_ACTION = re.compile(r"action_(0|[1-9][0-9]*)")
_MAX_LISTED = 20


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class _Col:
    """One canonical column: its role, the file's name for it and its 0-based position."""

    role: str
    name: str
    index: int

    @property
    def integer(self) -> bool:
        return self.role not in _FLOAT_ROLES

    def label(self) -> str:
        return repr(self.name) if self.name == self.role else f"{self.name!r} ({self.role})"


def _listing(names: Sequence[str]) -> str:
    shown = [repr(n) for n in names[:_MAX_LISTED]]
    more = f", ... ({len(names) - _MAX_LISTED} more)" if len(names) > _MAX_LISTED else ""
    return "[" + ", ".join(shown) + more + "]"


def _layout(header: Sequence[str], mapping: Mapping[str, str], path: str) -> list[_Col]:
    """Resolve every canonical column to a column of the file (file order)."""
    where = f"Transitions file {path!r}"
    has = f"It has the columns {_listing(header)}"
    positions: dict[str, list[int]] = {}
    for i, name in enumerate(header):
        positions.setdefault(name, []).append(i)

    actions = _action_roles(positions, mapping, where, has, path)
    roles = [*_REQUIRED[:1], *actions, *_REQUIRED[1:], *_OPTIONAL]
    missing = [r for r in roles if r not in mapping and r in _REQUIRED and r not in positions]
    if missing:
        names = ", ".join(repr(m) for m in missing)
        plural = "s" if len(missing) > 1 else ""
        raise TransitionFileError(
            f"{where} is missing the required column{plural} {names}. {has}; map your own "
            f"names with columns={{{missing[0]!r}: 'yours'}} (CLI: --columns "
            f"{missing[0]}=yours).",
            path=path,
            column=missing[0],
        )
    return _resolve(roles, positions, mapping, where, has, path)


def _action_roles(
    positions: Mapping[str, list[int]], mapping: Mapping[str, str], where: str, has: str, path: str
) -> list[str]:
    """The action columns' roles action_0, action_1, ...: as mapped, or found in the file
    (consecutive from 0)."""
    mapped_actions = sorted(
        (k for k in mapping if _ACTION.fullmatch(k)), key=lambda k: int(k[len("action_") :])
    )
    if mapped_actions:
        return mapped_actions
    found = sorted(
        (n for n in positions if _ACTION.fullmatch(n)), key=lambda n: int(n[len("action_") :])
    )
    if not found:
        raise TransitionFileError(
            f"{where} has no action columns: it needs action_0, action_1, ... (one per "
            f"agent, consecutive from 0). {has}; map your own names with "
            "columns={'action_0': 'yours', ...} (CLI: --columns action_0=yours,...).",
            path=path,
        )
    indices = [int(n[len("action_") :]) for n in found]
    if indices != list(range(len(indices))):
        gap = min(set(range(indices[-1] + 1)) - set(indices))
        raise TransitionFileError(
            f"{where} has the action columns {', '.join(found)}: action columns must be "
            f"consecutive from action_0 (action_{gap} is missing). {has}; map your own "
            "names with columns={'action_0': 'yours', ...} (CLI: --columns "
            "action_0=yours,...).",
            path=path,
        )
    return found


def _resolve(
    roles: Sequence[str],
    positions: Mapping[str, list[int]],
    mapping: Mapping[str, str],
    where: str,
    has: str,
    path: str,
) -> list[_Col]:
    """Each role's column of the file: its mapped name or its own, present and unique, and
    no column read as two roles; optional roles the file lacks are left out."""
    cols: list[_Col] = []
    used: dict[str, str] = {}
    for role in roles:
        name = mapping.get(role, role)
        if name not in positions:
            if role in mapping:
                raise TransitionFileError(
                    f"{where} has no column {name!r} (given for {role!r} by columns=). {has}.",
                    path=path,
                    column=name,
                )
            continue  # an optional column the file does not have
        if len(positions[name]) > 1:
            at = " and ".join(str(i + 1) for i in positions[name])
            raise TransitionFileError(
                f"{where} has the column name {name!r} more than once (columns {at}); the "
                f"column read as {role!r} must have a unique name.",
                path=path,
                column=name,
            )
        if name in used:
            raise TransitionFileError(
                f"{where}: the column {name!r} would be read both as {used[name]!r} and as "
                f"{role!r}; give {role!r} its own column with columns=.",
                path=path,
                column=name,
            )
        used[name] = role
        cols.append(_Col(role, name, positions[name][0]))
    return cols
