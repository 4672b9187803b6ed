"""Scenario files: TOML in (with file and line in every error), fully resolved TOML out.

A file overrides any subset of the ``paper`` scenario's keys; unknown keys are refused with a
did-you-mean suggestion, and every error names the file and, where it can be found, the line
of the offending key. :func:`scenario_to_toml` writes the fully resolved scenario, which
:func:`load_scenario` reads back equal.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
import warnings
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from fluxpilot.config.distributions import Distribution
from fluxpilot.config.scenario import (BUILTIN, PAPER, SECTIONS, Gas, Prior, Scenario,
                                      moved_starts, site_starts, source_position)
from fluxpilot.config.stability import STABILITY_LETTERS
from fluxpilot.config.validation import Range, check_number, fail, field_range
from fluxpilot.errors import ScenarioError

__all__ = ["load_scenario", "scenario_from_mapping", "scenario_to_dict", "scenario_to_toml"]

_TOP_LEVEL = ("name", "starts", *SECTIONS)
SCENARIO_HEADER = "# fluxpilot scenario (fully resolved)"
"""The first line of :func:`scenario_to_toml`'s text: how a folder tells its written
scenario from a user's file of the same name."""


def _unknown(name: str, value, candidates, section: str = "") -> None:
    """Refuse the unknown key ``name`` of ``section`` (``""``: the top level). A name with
    other characters than a plain dotted key's is shown quoted (``"wind_speed_m_s "``, a
    space, had read as the key it resembles), and a quoted name with a dot in it
    (``"weather.wind_speed_m_s"``: one name) is said to be one."""
    key = f"{section}.{name}" if section else name     # ScenarioError quotes it
    near = difflib.get_close_matches(name.strip(), list(candidates), n=1, cutoff=0.6)
    hint = f"; did you mean '{(section + '.' if section else '') + near[0]}'?" if near else ""
    if "." in name and name.split(".")[0].strip() in candidates:
        table = ".".join(p for p in (section, *name.split(".")[:-1]) if p)
        hint = (f"; a quoted key with a dot is one name: write {name} unquoted (or under "
                f"[{table}])")
    elif not section:
        # a table's key written above every table ("stability" with no [weather]), or a
        # sweep file's key in a scenario file, had been only "unknown key"
        tables = [t for t, cls in SECTIONS.items()
                  if name in {f.name for f in fields(cls)} | ({"mode"} if cls is Prior else set())]
        if tables:
            hint = (f"; {name} is a key of the table {' and '.join(f'[{t}]' for t in tables)}:"
                    f" write it below [{tables[0]}]")
        elif name == "base":
            hint = ("; base belongs to sweep files, under [sweep] (a scenario file "
                    "overrides the paper scenario)")
    raise ScenarioError(key, value, "unknown key" + hint +
                        f" (allowed: {', '.join(sorted(candidates))})")


def _prior_kwargs(value: Mapping, kwargs: dict) -> dict:
    """``prior.mode`` in place of ``prior.geometric_sd``: mode = median exp(-ln(gsd)^2)."""
    if "mode" not in value:
        return kwargs
    if "geometric_sd" in value:
        fail("prior.mode", value["mode"], "give prior.mode or prior.geometric_sd, not both")
    mode = check_number("prior.mode", kwargs.pop("mode"), Range(0.0, lo_open=True))
    median = check_number("prior.median", kwargs["median"], Range(0.0, lo_open=True))
    if not mode < median:
        fail("prior.mode", mode, f"must be < prior.median ({median:g}) for a lognormal")
    gsd = math.exp(math.sqrt(math.log(median / mode)))
    hi = field_range(Prior, "geometric_sd").hi
    if not gsd <= hi:        # reported as the key the user wrote, not the one derived from it
        fail("prior.mode", mode, f"gives a geometric sd of {gsd:.4g}, above its {hi:g}: must "
             f"be >= {median * math.exp(-math.log(hi) ** 2):.4g} for prior.median = "
             f"{median:g}")
    kwargs["geometric_sd"] = gsd
    return kwargs


def plain_values(data: Any) -> Any:
    """``data`` with numpy numbers and arrays as Python's (nested mappings, lists and tuples
    too): what a mapping built in Python may hold where TOML holds ints, floats and lists
    (``np.arange(8, 17, 8)`` as an axis had passed the checks, then failed to be written).

    Examples
    --------
    >>> plain_values({"a": [np.int64(8), np.float32(0.5)], "b": np.arange(2)})
    {'a': [8, 0.5], 'b': [0, 1]}
    """
    if isinstance(data, np.generic):
        return data.item()
    if isinstance(data, np.ndarray):
        return data.tolist()
    if isinstance(data, Mapping):
        return {k: plain_values(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return type(data)(plain_values(v) for v in data)
    return data


def scenario_from_mapping(data: Mapping[str, Any], base: Scenario = PAPER) -> Scenario:
    """Build a scenario from a nested mapping (as read from TOML) overriding ``base``.

    ``prior.mode`` may replace ``prior.geometric_sd``. Unknown keys are rejected with a
    did-you-mean suggestion. Numpy numbers are taken as Python's (:func:`plain_values`).
    A section's warning (an inflation that does not spend the update) is given once the
    whole scenario is valid: a file refused for another key gives its error alone, not a
    warning before it.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scenario = _scenario_from_mapping(data, base)
    for w in caught:
        # given on every call, not once per place: the catch above resets the registries
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return scenario


def _scenario_from_mapping(data: Mapping[str, Any], base: Scenario) -> Scenario:
    """:func:`scenario_from_mapping`, its warnings given as they come."""
    if not isinstance(data, Mapping):
        raise ScenarioError("", data, "a scenario must be a table of tables")
    data = plain_values(data)
    changes: dict[str, Any] = {}
    for section, value in data.items():
        if section not in _TOP_LEVEL:
            _unknown(section, value, _TOP_LEVEL)
        if section == "name":
            changes["name"] = value
            continue
        if section == "starts":
            if not isinstance(value, Mapping):
                fail("starts", value, "must be a table of name = [i, j]")
            continue
        if not isinstance(value, Mapping):
            fail(section, value, f"must be a table: write [{section}] and its keys below it")
        cls = SECTIONS[section]
        current = getattr(base, section)
        allowed = {f.name for f in fields(cls)} | ({"mode"} if cls is Prior else set())
        kwargs = {f.name: getattr(current, f.name) for f in fields(cls)}
        for key, v in value.items():
            if key not in allowed:
                _unknown(key, v, allowed, section)
            kwargs[key] = v
        if cls is Prior:
            kwargs = _prior_kwargs(value, kwargs)
        if cls is Gas and "molar_mass_g_mol" not in value and \
                str(value.get("name", current.name)).upper() != current.name.upper():
            kwargs["molar_mass_g_mol"] = None     # another gas's, not the base's
        changes[section] = cls(**kwargs)
    given = data.get("source")
    src = changes.get("source", base.source)
    if isinstance(given, Mapping) and not src.known:
        # written, even at the default the dataclass cannot tell from none
        for key in ("x_m", "y_m"):
            if key in given:
                fail(f"source.{key}", given[key], 'a position belongs to location = "known"; '
                     "an unknown location's sources sit at candidate cells: leave x_m and "
                     "y_m out")
    if isinstance(given, Mapping) and src.known and src.cells is not None:
        if "count" in given and given["count"] != len(src.cells):
            fail("source.count", given["count"], f"source.cells gives {len(src.cells)} known "
                 "sources: leave count out, known sources count their cells")
        # x_m, y_m beside known cells: only as the cells imply them (a resolved file)
        xy = source_position(src, changes.get("grid", base.grid))
        for n, key in enumerate(("x_m", "y_m")):
            if key in given and given[key] != xy[n]:
                fail(f"source.{key}", given[key], "known sources are given by x_m, y_m or by "
                     "cells, not both: leave x_m and y_m out beside cells")
    # starts the base did not name (the paper's, or the ones its own wind gave) follow the
    # site and wind: the paper's starts on the paper's site, elsewhere the wind's. A base
    # that named none had kept its own wind's, and a sweep over the wind flew "upwind" from
    # a downwind cell; a start the base named stays where it put it
    starts = moved_starts(base.starts, (base.grid, base.source, base.weather),
                          tuple(changes.get(k, getattr(base, k))
                                for k in ("grid", "source", "weather")))
    value = data.get("starts", {})
    starts.update({k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
    if starts != base.starts:
        changes["starts"] = starts
    return replace(base, **changes)


def _locate(text: str, key: str) -> int | None:
    r"""Best-effort 1-based line of a dotted key in TOML text (None if not found): where it,
    or the longest part of it that the text names, is set. Tables (``[weather]``), dotted
    keys (``weather.wind_speed_m_s = 3``) and inline tables (``weather = { ... }``) count;
    a key inside a value (a distribution's ``choice``) is found at the value's key.

    Examples
    --------
    >>> text = 'name = "a"\nweather.stability = ["B",\n  "Q"]\n[grid]\nnx = 3\n'
    >>> _locate(text, "weather.stability.choice"), _locate(text, "grid.nx"), _locate(text, "grid")
    (2, 5, 4)
    >>> _locate('[source]\ncells = [\n  [1, 1],\n  [2, 2]\n]\nlocation = "x"\n', "source.location")
    6
    >>> _locate('name = "a"\n[[grid]]\nnx = 3\n', "grid")
    2
    >>> _locate('[weather]\nstability = "B"\nwind_speed_m_s.uniform = [8.0, 2.0]\n',
    ...         "weather.wind_speed_m_s")
    3
    """
    if not key:
        return None
    text = text.removeprefix("\ufeff")    # as the reader skips it: line 1 is the BOM's line
    # a whole line [name], [a.b] or [[name]] (an array of tables, which no scenario key is):
    # not a row [1, 1], of a list written one row per line
    # a key's parts: bare, or quoted with any characters ("Bad!" had matched no key, and its
    # error was put on the table's line)
    part = r"""(?:[A-Za-z0-9_\-]+|"(?:[^"\\]|\\.)*"|'[^']*')"""
    key_re = rf"{part}(?:\s*\.\s*{part})*"
    header = re.compile(rf"^\s*\[\[?\s*({key_re})\s*\]\]?\s*(#.*)?$")
    assign = re.compile(rf"^\s*({key_re})\s*=")
    inline = re.compile(r"([A-Za-z0-9_\-]+)\s*=")

    def unquoted(p: str) -> str:
        if not p.startswith('"'):
            return p.strip("'")
        try:       # a basic string's escapes (\" or \u0041) as tomllib decodes them
            return next(iter(tomllib.loads(f"{p} = 0")))
        except (tomllib.TOMLDecodeError, StopIteration):
            return p.strip('"')

    def dotted(k: str) -> str:
        return ".".join(unquoted(p) for p in re.findall(part, k))

    found: dict[str, int] = {}
    current = ""
    for lineno, line in enumerate(text.splitlines(), start=1):
        m = header.match(line)
        if m:
            current = dotted(m.group(1))
            found.setdefault(current, lineno)
            continue
        m = assign.match(line)
        if m:
            full = (current + "." if current else "") + dotted(m.group(1))
            # and the tables a dotted key makes: wind_speed_m_s.uniform = [8, 2] sets
            # wind_speed_m_s here (its error had been put on the [weather] line)
            names = full.split(".")
            for n in range(len(current.split(".")) + 1 if current else 1, len(names) + 1):
                found.setdefault(".".join(names[:n]), lineno)
            for sub in inline.findall(line[m.end():].split("#")[0]):
                found.setdefault(f"{full}.{sub}", lineno)
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in found:
            return found[".".join(parts[:n])]
    return None


_KEY_PART = r"""(?:[A-Za-z0-9_\-]+|"(?:[^"\\]|\\.)*"|'[^']*')"""
_KEY = rf"{_KEY_PART}(?:\s*\.\s*{_KEY_PART})*"


def _without_comment(text: str) -> str:
    """``text`` up to a ``#`` that is not inside a quoted string, stripped."""
    quote_char = None
    for i, ch in enumerate(text):
        if quote_char:
            if ch == quote_char:
                quote_char = None
        elif ch in "\"'":
            quote_char = ch
        elif ch == "#":
            return text[:i].strip()
    return text.strip()


def _toml_words(msg: str, lines: list[str], line: int) -> str | None:
    """tomllib's error ``msg`` about line ``line`` (1-based) of ``lines`` in words that name
    the key and say what TOML allows, for the slips a scenario's author makes (an unquoted
    class letter, a unit after a number, a key set twice); None for another error, or a
    line that is no ``key = value`` or ``[table]`` (the continuation of a list).

    Examples
    --------
    >>> _toml_words("Invalid value (at line 2, column 13)", ["[weather]", "stability = D"],
    ...             2)[-32:]
    'text in quotes (stability = "D")'
    >>> _toml_words("Expected newline or end of document after a statement (at line 1, "
    ...             "column 20)", ["wind_speed_m_s = 4 m/s  # m/s"], 1)[:61]
    'wind_speed_m_s = 4 m/s: a key takes one value: a number alone'
    """
    if not 1 <= line <= len(lines):
        return None
    text = lines[line - 1].rstrip("\r")
    header = re.match(rf"\s*(\[\[?\s*{_KEY}\s*\]\]?)", text)
    assign = re.match(rf"\s*({_KEY})\s*=(.*)$", text)
    if msg.startswith(("Cannot overwrite a value", "Cannot declare", "Cannot mutate")):
        # tomllib's words name neither the key nor the fault (a Python tuple, at most)
        if header:
            return (f"the table {header.group(1)} was already set above (as a [table], by "
                    "dotted keys or as a value): give it once, with all its keys under it")
        if not assign:
            return None
        key = assign.group(1)
        again = re.compile(rf"\s*{re.escape(key)}\s*=")
        parts = re.findall(_KEY_PART, key)
        if any(again.match(earlier) for earlier in lines[:line - 1]) or len(parts) == 1:
            return f"the key {key} is given twice in its table (a TOML key may be set once)"
        parent = ".".join(parts[:-1])
        return (f"{key} sets {parent} again, which an earlier line set as a value or an "
                "inline table: a name is set once in TOML, as a value, an inline table, a "
                f"[table] or dotted keys (a distribution in one place: {parent} = "
                "{ choice = [...] })")
    if not assign:
        return None
    key, value = assign.group(1), _without_comment(assign.group(2))
    if msg.startswith("Invalid value"):
        if re.fullmatch(r"[A-Za-z][\w\- ]*", value):
            return (f"{key} = {value}: not a TOML value: a number is written in digits, text "
                    f'in quotes ({key} = "{value}")')
        return (f"{key} = {value}: not a TOML value (a number, a \"quoted text\", a [list] or "
                "a { table })")
    if msg.startswith("Expected newline or end of document after a statement") and value:
        return (f"{key} = {value}: a key takes one value: a number alone, in the unit its name "
                "says (no unit after it), a \"quoted text\", a [list] or a { table }")
    return None


def parse_toml(text: str, *, file: str) -> dict:
    """``tomllib.loads`` with its errors as :class:`ScenarioError` naming ``file`` and the line;
    a leading byte-order mark (as some Windows editors write) is skipped."""
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"line (\d+)", msg)
        line = int(m.group(1)) if m else None
        # tomllib counts "\n" alone (splitlines also splits on U+2028, which a comment holds)
        lines = text.removeprefix("\ufeff").split("\n")
        said = _toml_words(msg, lines, line) if line is not None else None
        raise ScenarioError("", None, f"invalid TOML: {said or msg}", file=file,
                            line=line) from None
    except RecursionError:  # tomllib recurses once per nested array or inline table
        raise ScenarioError("", None, "is nested too deeply", file=file) from None
    except ValueError as exc:  # e.g. an integer literal over Python's 4300-digit limit
        why = str(exc)
        if "digits" in why or "int_max_str_digits" in why:
            why = "an integer with more than 4300 digits (no scenario number is that long)"
        raise ScenarioError("", None, f"invalid TOML: {why}"[:300], file=file) from None


MAX_TOML_BYTES = 16 * 2**20
"""Largest scenario or sweep file read (bytes): a base of /dev/zero had been read until the
memory ran out."""


def read_text(path: str | os.PathLike, what: str = "scenario") -> str:
    """UTF-8 text of a file, with missing, unreadable, non-UTF-8 and over-large (above
    :data:`MAX_TOML_BYTES`; a pipe is read too) files as ScenarioError."""
    shown = str(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ScenarioError("", None, f"{what} file not found", file=shown) from None
    except IsADirectoryError:
        raise ScenarioError("", None, f"is a directory, not a {what} TOML file",
                            file=shown) from None
    except OSError as exc:
        raise ScenarioError("", None, f"cannot be read ({exc.strerror})", file=shown) from None
    if len(raw) > MAX_TOML_BYTES:
        raise ScenarioError("", None, f"is larger than {MAX_TOML_BYTES // 2**20} MiB: not a "
                            f"{what} TOML file", file=shown)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError("", None, f"is not UTF-8 text (byte {exc.start})",
                            file=shown) from None


def load_scenario(path: str | os.PathLike | Scenario | None) -> Scenario:
    """Load a scenario: ``None`` gives :data:`PAPER`, a Scenario itself, a built-in name
    (``"paper"``, ``"survey"``, :data:`~fluxpilot.config.scenario.BUILTIN`) that scenario,
    anything else a TOML file (without a ``name``, it keeps the paper's: a run or a sweep's
    cell records its scenario's name, and a name taken from the file would tell two copies
    of one scenario apart).

    Raises
    ------
    ScenarioError
        Unreadable file, bad TOML (with its line) or a bad key or value (with its line), or
        a built-in name that is also a file in the current folder.
    """
    if path is None:
        return PAPER
    if isinstance(path, Scenario):
        return path    # already loaded: passing one on is no mistake to fail on
    if str(path) in BUILTIN:
        if Path(path).is_file():
            # a file of that name here would otherwise be passed over for the built-in one
            # without a word (as the policies refuse a run folder named like a baseline)
            raise ScenarioError("", None, f"names both the built-in scenario {path} and the "
                                f"file {path} here: write ./{path} for the file, or run from "
                                "another folder for the built-in one", file=str(path))
        return BUILTIN[str(path)]
    shown = str(path)
    names = ", ".join(BUILTIN)
    if not shown:
        raise ScenarioError("", None, f"no scenario named: give a TOML file or a built-in name "
                            f"({names})", file="''")
    if not Path(path).exists() and "/" not in shown and not shown.endswith(".toml"):
        import difflib
        near = difflib.get_close_matches(shown, list(BUILTIN), n=1, cutoff=0.6)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise ScenarioError("", None, f"is neither a scenario file nor a built-in scenario "
                            f"({names}){hint}",
                            file=shown if shown.strip() == shown else repr(shown))
    text = read_text(path)
    data = parse_toml(text, file=shown)
    try:
        return scenario_from_mapping(data)
    except ScenarioError as exc:
        raise exc.located(shown, _locate(text, exc.key)) from None
    except RecursionError:
        raise ScenarioError("", None, "is nested too deeply", file=shown) from None


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n",
                 "\f": "\\f", "\r": "\\r"}


def toml_string(v: str) -> str:
    r"""``v`` as a TOML basic string: UTF-8 as it is, but for the quote, the backslash and the
    control characters, which TOML wants escaped (a surrogate pair, as ``json.dumps`` writes
    a character beyond U+FFFF, is not allowed).

    Examples
    --------
    >>> print(toml_string('caf\u00e9 \U0001f600 "x"\n'))
    "café 😀 \"x\"\n"
    >>> tomllib.loads("k = " + toml_string("a\x7fb\x00"))["k"] == "a\x7fb\x00"
    True
    """
    return '"' + "".join(_TOML_ESCAPES.get(ch) or (f"\\u{ord(ch):04x}" if ord(ch) < 0x20
                                                    or ord(ch) == 0x7f else ch)
                         for ch in v) + '"'


def _toml_value(v) -> str:
    if isinstance(v, Distribution):
        (kind, params), = v.to_toml().items()
        return "{ " + f"{kind} = {_toml_value(params)}" + " }"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _stability_toml(v) -> str:
    """A stability class (or a choice of them) as the user writes it: ``"B"``, not 2."""
    if isinstance(v, Distribution):
        (kind, params), = v.to_toml().items()
        return "{ " + f"{kind} = {_toml_value([STABILITY_LETTERS[int(c)] for c in params])}" + " }"
    return _toml_value(STABILITY_LETTERS[int(v)])


def scenario_to_dict(s: Scenario) -> dict:
    """The resolved scenario as data (``fluxpilot scenario --json``, a reproduction's
    results.json): the keys of :func:`scenario_to_toml`, with every start and the known
    cells' ``count`` (and one cell's ``x_m``, ``y_m``), which the TOML leaves to the site and
    the cells.
    :func:`scenario_from_mapping` reads it back.

    >>> scenario_to_dict(PAPER)["starts"]
    {'upwind': [0, 9], 'crosswind': [0, 0], 'downwind': [9, 0]}
    """
    data = tomllib.loads(scenario_to_toml(s))
    data["starts"] = {k: [int(v[0]), int(v[1])] for k, v in s.starts.items()}
    src = s.source
    if src.known and src.cells is not None:
        data["source"]["count"] = int(src.count)
        if src.count == 1:     # several cells have no one position (x_m, y_m kept the default)
            data["source"].update(x_m=float(src.x_m), y_m=float(src.y_m))
    return data


def scenario_differences(a: Scenario, b: Scenario) -> list[tuple[str, Any, Any]]:
    """The keys whose values differ between ``a`` and ``b``, as ``(key, value in a, value
    in b)`` in the order :func:`scenario_to_dict` writes them (``name`` included).

    >>> b = scenario_from_mapping({"flight": {"observations": 32}})
    >>> scenario_differences(PAPER, b)
    [('flight.observations', 16, 32)]
    """
    da, db = scenario_to_dict(a), scenario_to_dict(b)
    out = []
    for key in dict.fromkeys([*da, *db]):
        va, vb = da.get(key), db.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += [(f"{key}.{k}", va.get(k), vb.get(k)) for k in dict.fromkeys([*va, *vb])
                    if va.get(k) != vb.get(k)]
        elif va != vb:
            out.append((key, va, vb))
    return out


def scenario_to_toml(s: Scenario) -> str:
    """The fully resolved scenario as TOML text; :func:`load_scenario` reads it back equal.

    Examples
    --------
    >>> scenario_from_mapping(tomllib.loads(scenario_to_toml(PAPER))) == PAPER
    True
    """
    lines = [SCENARIO_HEADER, f"name = {_toml_value(s.name)}", ""]
    for section in SECTIONS:
        obj = getattr(s, section)
        lines.append(f"[{section}]")
        for f in fields(obj):
            v = getattr(obj, f.name)
            if v is None or (section == "source" and not obj.known and f.name in ("x_m", "y_m")):
                continue
            # known cells decide x_m, y_m and count: written too, a copy with other cells or
            # another cell size was refused for keys the user never wrote
            if (section == "source" and obj.known and obj.cells is not None
                    and f.name in ("x_m", "y_m", "count")):
                continue
            text = (_stability_toml(v) if (section, f.name) == ("weather", "stability")
                    else _toml_value(v))
            lines.append(f"{f.name} = {text}")
        lines.append("")
    # the starts the site and wind place are a comment, not keys: a copy of this file
    # with another wind moves them, as a file that names none does (named here, they had
    # stayed on the old wind's cells, and "upwind" flew from inside the plume)
    placed = site_starts(s.grid, s.source, s.weather)
    lines.append("[starts]")
    follow = [n for n, cell in s.starts.items() if placed.get(n) == cell]
    if follow:
        lines.append("# placed by the site and wind, and moved with them: "
                     + ", ".join(f"{n} = {_toml_value(list(s.starts[n]))}" for n in follow))
    for name, cell in s.starts.items():
        if name not in follow:
            lines.append(f"{name} = {_toml_value(list(cell))}")
    lines.append("")
    return "\n".join(lines)
