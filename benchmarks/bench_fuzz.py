"""Fuzz benchmark: thousands of hostile inputs, and not one traceback, crash or NaN.

Four families of inputs, generated from one seed (``random.Random``; the case number and the
seed decide every byte, so a failure is replayed with ``--case N``):

``toml``
    scenario files: keys of every table set to values at, inside and beyond their declared
    ranges (boundaries, 5e-324, 1e308, NaN, infinities, 64-bit and 5000-digit integers,
    strings, arrays, tables), unknown keys and tables, named starts, deep nesting, broken
    syntax, bytes that are not UTF-8; run through ``scenario``, ``field``, ``policy``,
    ``evaluate``, ``simulate``, ``train``, ``infer`` and ``plan``.
``csv``
    flight logs: a simulated log with cells replaced (NaN, inf, blanks, huge or negative
    numbers, text), columns dropped, doubled or renamed (GasFlux names too), rows shuffled,
    multiplied or cut, NUL and non-UTF-8 bytes, a BOM, CRLF; through ``infer`` (also from
    standard input) and ``next``.
``cli``
    argument lists built from the parser itself: every command, its flags in any order with
    values valid, malformed or extreme (``nan``, ``1e309``, ``1,500,000``, 10**19, a
    300-character name, ``-``, a folder where a file belongs).
``runs``
    run folders, complete or interrupted, with files truncated, flipped, deleted or
    replaced, arrays of other shapes, dtypes or values, run.json fields of any type, RNG
    states numpy refuses, edited scenarios (with run.json's hash fixed up half the time);
    through ``policy``, ``evaluate``, ``plan``, ``next``, ``simulate``, ``train --resume``
    and a plain rerun of ``train``.

Each case runs in-process (``fluxpilot.cli.main.main(argv)``) in a worker process; a worker
that dies by a signal is a crash (the case it was running is recorded, and a new worker goes
on). Every 25th case also runs as ``python -m fluxpilot`` in its own process. A case passes
when

* nothing escapes ``main`` (no traceback) and no process dies by a signal;
* the exit status is 0, 2 or 3 (``--strict``);
* exit 2 prints exactly one line that is not a warning, and it says ``error``;
* exit 0 prints no NaN or infinity anywhere (stdout, and files it wrote: logs, plans), and
  what ``--json`` prints parses as strict JSON.

    python benchmarks/bench_fuzz.py [--cases 2000] [--seed 0] [--workers 2] [--case N]

Prints the counts per family and outcome, every failure (case, argv, the message), and the
time; exits 1 if any case failed. Inputs are biased to stay cheap (a handful of flights and
training episodes per case) so that thousands run in minutes; ``sweep`` is left out (it
launches whole experiment grids).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from fluxpilot.cli import argtypes

FAMILIES = ("toml", "csv", "cli", "runs")
CASE_TIMEOUT_S = 90
_NAN_TEXT = re.compile(r"(?<![A-Za-z_])(nan|inf|infinity)(?![A-Za-z_])", re.IGNORECASE)


@dataclass
class Case:
    """One fuzz input: files to create in a fresh folder, the argv, optional stdin."""

    family: str
    argv: list
    files: dict = field(default_factory=dict)      # relative path -> bytes
    copies: dict = field(default_factory=dict)     # relative path -> template folder name
    edits: list = field(default_factory=list)      # (relative path, callable(Path, rng))
    stdin: bytes | None = None
    outputs: tuple = ()                            # files whose content is checked on exit 0


# -- values -----------------------------------------------------------------------------------

WEIRD_NUMBERS = ["0", "-0", "-1", "1", "5e-324", "1e-300", "1e308", "1e309", "-1e309", "nan",
                 "inf", "-inf", "NaN", "+inf", "9223372036854775807", "9223372036854775808",
                 "18446744073709551616", "1" + "0" * 400, "1" * 5000, "0x10", "1_000",
                 "1,500,000", "1,50", " 7", "7 ", "", "abc", "١٢", "1e3", "3.5", "-2.5",
                 "10000000000000000000"]


def toml_value(v) -> str:
    """Python value -> TOML literal (floats by repr, nan/inf spelled as TOML spells them)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v) if abs(v) < 10**4000 else "1" * 4500
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def number_for(rnd: random.Random, rule, default, *, valid: bool = False):
    """A value for a numeric key: typical, at a boundary, just beyond it, or of another kind
    (``valid``: only the first two)."""
    lo, hi = rule.lo, rule.hi
    r = rnd.random() * (0.65 if valid else 1.0)
    if r < 0.45:  # inside the range, log-uniform between the default's neighbours
        base = default if isinstance(default, (int, float)) and default else (lo or 1.0)
        v = base * math.exp(rnd.uniform(-1.5, 1.5))
        if lo is not None:
            v = max(v, lo)
        if hi is not None:
            v = min(v, hi)
        return int(round(v)) if rule.integer else v
    if r < 0.65:  # a boundary (expensive extremes included)
        b = rnd.choice([x for x in (lo, hi) if x is not None] or [0.0])
        return int(b) if rule.integer else float(b)
    if r < 0.8:  # just beyond a boundary
        b = rnd.choice([x for x in (lo, hi) if x is not None] or [0.0])
        return (b - 1 if b == lo else b + 1) if rule.integer else \
            (b - abs(b) * 1e-9 - 1e-12 if b == lo else b + abs(b) * 1e-9 + 1e-12)
    return rnd.choice([float("nan"), float("inf"), -float("inf"), 5e-324, 1e308, -1e308, 0,
                       -1, 2**63 - 1, 2**63, 10**5000, "12", True, [1, 2], {"a": 1}, 1.5])


def scenario_toml(rnd: random.Random) -> bytes:
    """A scenario file: a few keys overridden with fuzzed values, sometimes broken."""
    from dataclasses import fields as dc_fields

    from fluxpilot.config.scenario import SECTIONS

    tables: dict[str, dict] = {}
    valid = rnd.random() < 0.5  # half the files keep every value inside its range
    for _ in range(rnd.randint(1, 4)):
        section = rnd.choice(list(SECTIONS))
        cls = SECTIONS[section]
        f = rnd.choice(list(dc_fields(cls)))
        rule = f.metadata.get("range")
        if rule is not None:
            v = number_for(rnd, rule, f.default, valid=valid)
        elif f.name == "stability":
            v = rnd.choice(["A", "F", "G", 0, 7, 2, "b", "", 3.5])
        else:
            v = rnd.choice(["CO2", "", "x" * 500, "\x07", 1, "methane"])
        tables.setdefault(section, {})[f.name] = v
    r = rnd.random() * (2.0 if valid else 1.0)
    if r < 0.05:
        tables.setdefault(rnd.choice(list(SECTIONS)), {})["no_such_key"] = 1
    elif r < 0.1:
        tables["starts"] = {rnd.choice(["upwind", "Bad Name", "x" * 80, "a"]):
                            rnd.choice([[0, 0], [9, 9], [10, 0], [-1, 2], [1], "0,0",
                                        [1.5, 2], [True, 1]])}
    lines = []
    if rnd.random() < 0.1:
        lines.append(f"name = {toml_value(rnd.choice(['', 'x' * 300, 'ok', 7]))}")
    for section, kv in tables.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in kv.items()]
    text = "\n".join(lines) + "\n"
    r = rnd.random() * (5.0 if valid else 1.0)
    if r < 0.06:
        text = text[:rnd.randint(0, len(text))]
    elif r < 0.1:
        text = "a = " + "[" * rnd.choice([50, 2000, 100_000]) + "]" * 3
    elif r < 0.13:
        text = "[grid]\nnx = " + "9" * 4400 + "\n"
    elif r < 0.16:
        raw = bytearray(text.encode())
        for _ in range(3):
            raw.insert(rnd.randint(0, len(raw)), rnd.randint(0, 255))
        return bytes(raw)
    elif r < 0.18:
        text = "[grid\nnx = 3"
    return text.encode()


# -- flight logs ------------------------------------------------------------------------------

CELL_TOKENS = ["nan", "NaN", "inf", "-inf", "", " ", "1e309", "-1", "-0.0", "1e308",
               "100001", "99999.9", "abc", "1,5", "0x1F", "1e-400", "９", "+5", "5e-324",
               "1" * 400, "400", "400.0e0", "2024-06-01T10:00:00Z", "2024-13-01T10:00:00"]
GASFLUX = ["timestamp", "latitude", "longitude", "height", "windspeed", "winddir",
           "temperature", "pressure", "co2"]


def fuzz_log(rnd: random.Random, text: str) -> bytes:
    """The simulated log with a few destructive edits."""
    rows = [line.split(",") for line in text.splitlines()]
    if rnd.random() < 0.5:  # mild: values that a real log could hold, all allowed
        return _mild_log(rnd, rows)
    for _ in range(rnd.randint(1, 3)):
        if not rows or not rows[0]:
            break
        r = rnd.random()
        if r < 0.35 and len(rows) > 1:
            i = rnd.randrange(1, len(rows))
            j = rnd.randrange(len(rows[i]))
            rows[i][j] = rnd.choice(CELL_TOKENS)
        elif r < 0.45:
            j = rnd.randrange(max(len(rows[0]), 1))
            rows = [row[:j] + row[j + 1:] for row in rows]
        elif r < 0.5:
            j = rnd.randrange(len(rows[0]))
            rows = [row + [row[j] if j < len(row) else ""] for row in rows]
        elif r < 0.6:
            j = rnd.randrange(len(rows[0]))
            rows[0][j] = rnd.choice(GASFLUX + ["X_M", " co2_ppm ", "co2ppm", "", "time",
                                               "sigma_ppm", "lat", "lon", "alt_m", "z"])
        elif r < 0.65:
            body = rows[1:]
            rnd.shuffle(body)
            rows = rows[:1] + body
        elif r < 0.7:
            rows = rows[:1] + rows[1:] * rnd.choice([2, 10, 25])
        elif r < 0.75:
            rows = rows[:rnd.randint(0, min(3, len(rows)))]
        elif r < 0.8 and len(rows) > 1:
            i = rnd.randrange(1, len(rows))
            rows[i] = rows[i][:rnd.randint(0, len(rows[i]))]
        elif r < 0.85:
            j = rnd.randrange(len(rows[0]))
            val = rnd.choice(["1e6", "-5", "0", "999999", "1000.5", "-0.001"])
            for row in rows[1:]:
                if j < len(row):
                    row[j] = val
        else:
            pass  # byte-level damage below
    data = "\n".join(",".join(row) for row in rows) + "\n"
    if rnd.random() < 0.1:
        data = data.replace("\n", "\r\n")
    raw = data.encode()
    r = rnd.random()
    if r < 0.05:
        raw = b"\xef\xbb\xbf" + raw
    elif r < 0.1:
        raw = raw[:rnd.randint(0, len(raw))]
    elif r < 0.15:
        b = bytearray(raw)
        for _ in range(rnd.randint(1, 4)):
            b[rnd.randrange(len(b))] = rnd.choice([0, 0xFF, 0xC3, 0x0A, 0x2C, 0x22])
        raw = bytes(b)
    elif r < 0.17:
        raw = os.urandom(rnd.randint(0, 400)) if rnd.random() < 0.5 else b""
    return raw


def _mild_log(rnd: random.Random, rows: list) -> bytes:
    """A log that stays inside the format: readings scaled, shifted, noisy, few or many,
    positions moved within the domain, some rows repeated or dropped."""
    head, body = rows[0], [list(r) for r in rows[1:]]
    col = {name: j for j, name in enumerate(head)}
    for _ in range(rnd.randint(1, 3)):
        r = rnd.random()
        if r < 0.25 and "co2_ppm" in col:
            f = rnd.choice([0.0, 1e-3, 0.5, 2.0, 10.0, 100.0])
            add = rnd.choice([0.0, -399.0, 1e3, 5e4])
            for row in body:
                v = float(row[col["co2_ppm"]]) * f + add
                row[col["co2_ppm"]] = repr(min(max(v, 0.0), 1e5))
        elif r < 0.45:
            k = rnd.choice([1, 2, 12, 13, 50])
            body = body[:k] if rnd.random() < 0.5 else body[-k:]
        elif r < 0.6:
            body = body * rnd.choice([2, 4])
        elif r < 0.75 and "x_m" in col:
            dx = rnd.choice([-49.0, 0.0, 49.0, 400.0, 849.0])
            for row in body:
                row[col["x_m"]] = repr(min(max(float(row[col["x_m"]]) + dx, 0.0), 999.999))
        elif r < 0.85 and "z_m" in col:
            z = rnd.choice(["0", "1000", "0.001", "500"])
            for row in body:
                row[col["z_m"]] = z
        else:
            for row in body:
                if "co2_ppm" in col:
                    row[col["co2_ppm"]] = repr(400.0 + rnd.gauss(0.0, rnd.choice([1e-6, 30.0,
                                                                                    3e3])) ** 2)
    return ("\n".join(",".join(r) for r in [head] + body) + "\n").encode()


# -- run folders ------------------------------------------------------------------------------

def _edit_json(path: Path, rnd: random.Random) -> None:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return
    if not isinstance(info, dict):
        return
    key = rnd.choice(["status", "agent", "config", "episodes_done", "sha256", "run_id",
                      "format", "config.reward", "config.episodes", "config.batch",
                      "config.epsilon_decay", "config.learning_rate", "config.seed",
                      "config.gamma", "config.epsilon_min"])
    value = rnd.choice([None, "complete", "running", "failed", "interrupted", "x" * 300, -1, 0,
                        10**30, 1.5, float("nan"), [], {}, [[[[1]]]], "qlearning", "crps",
                        True, 2**63, -(2**63) - 1, 1e308, "1000"])
    if key.startswith("config.") and isinstance(info.get("config"), dict):
        info["config"][key.split(".", 1)[1]] = value
    else:
        info[key] = value
    text = json.dumps(info)
    if rnd.random() < 0.1:
        text = "[" * 100_000 + "]" * 100_000
    path.write_text(text)


def _edit_npz(path: Path, rnd: random.Random) -> None:
    import numpy as np

    try:
        z = dict(np.load(path, allow_pickle=False))
    except Exception:  # noqa: BLE001 - already damaged: leave it
        return
    if not z:
        return
    name = rnd.choice(sorted(z))
    a = z[name]
    r = rnd.random()
    if name == "meta":
        try:
            meta = json.loads(str(a))
        except (ValueError, RecursionError):
            return
        if not isinstance(meta, dict) or not isinstance(meta.get("rng_state"), dict):
            return
        k = rnd.choice(["rng_state", "episodes_done", "config", "wall_time_s", "run_id",
                        "scenario_sha256"])
        if k == "rng_state":
            st = meta["rng_state"]
            st = rnd.choice([
                {**st, "state": {"state": 2**200, "inc": 1}},
                {**st, "bit_generator": rnd.choice(["MT19937", "Philox", "os.system", ""])},
                {**st, "has_uint32": 10**40}, {**st, "state": {}}, {"bit_generator": "SFC64"},
                {"bit_generator": "MT19937", "state": {"key": [1] * 3, "pos": -1}}, "x", None])
            meta["rng_state"] = st
        else:
            meta[k] = rnd.choice([-1, 10**20, None, "x", 1.5, float("inf"), {}, [1]])
        z["meta"] = np.array(json.dumps(meta)) if rnd.random() < 0.9 else np.array(["a", "b"])
    elif r < 0.25:
        z[name] = a[: rnd.randint(0, max(len(a) - 1, 0))] if a.ndim else a
    elif r < 0.4:
        z[name] = a.reshape(-1) if a.ndim > 1 else a.reshape(1, -1)
    elif r < 0.55:
        with np.errstate(invalid="ignore"):  # a NaN or infinity cast to int64 is the point
            z[name] = a.astype(rnd.choice(["float32", "int64", "complex128", "bool", "<U3"]))
    elif r < 0.75 and a.dtype.kind == "f" and a.size:
        b = a.copy().reshape(-1)
        b[rnd.randrange(b.size)] = rnd.choice([np.nan, np.inf, -np.inf, 1e308])
        z[name] = b.reshape(a.shape)
    elif r < 0.85:
        z[name] = np.zeros((3, 3, 3, 3, 3))
    else:
        z.pop(name)
    np.savez(path, **z)


def _damage_bytes(path: Path, rnd: random.Random) -> None:
    raw = path.read_bytes() if path.exists() else b""
    r = rnd.random()
    if r < 0.3:
        path.write_bytes(raw[:rnd.randint(0, len(raw))])
    elif r < 0.6 and raw:
        b = bytearray(raw)
        for _ in range(rnd.randint(1, 5)):
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        path.write_bytes(bytes(b))
    elif r < 0.75:
        path.unlink(missing_ok=True)
    elif r < 0.85:
        path.write_bytes(os.urandom(rnd.randint(0, 2000)))
    else:
        import numpy as np
        with open(path, "wb") as fh:
            np.save(fh, np.zeros(10))


def _edit_toml(path: Path, rnd: random.Random) -> None:
    text = path.read_bytes().decode("utf-8", "replace") if path.exists() else ""
    extra = scenario_toml(rnd).decode("utf-8", "replace")
    if rnd.random() < 0.5:  # replace a table's values in place
        path.write_text(text + "\n" + extra)
    else:
        path.write_text(extra)


def _fix_sha(folder: Path) -> None:
    """Make run.json's hashes match the damaged files, so the deeper checks are reached."""
    import hashlib

    try:
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError, RecursionError):
        return
    if isinstance(info, dict) and isinstance(info.get("sha256"), dict):
        for name in list(info["sha256"]):
            p = folder / name
            if p.exists():
                info["sha256"][name] = hashlib.sha256(p.read_bytes()).hexdigest()
        (folder / "run.json").write_text(json.dumps(info))


def run_edits(rnd: random.Random, template: str) -> list:
    names = ["run.json", "scenario.toml", "q_table.npz", "learning_curve.npz"]
    if template == "unfinished":
        names.append("checkpoint.npz")
    edits = []
    for _ in range(rnd.randint(1, 3)):
        name = rnd.choice(names)
        r = rnd.random()
        if name == "run.json" and r < 0.7:
            edits.append((name, _edit_json))
        elif name == "scenario.toml" and r < 0.7:
            edits.append((name, _edit_toml))
        elif name.endswith(".npz") and r < 0.6:
            edits.append((name, _edit_npz))
        else:
            edits.append((name, _damage_bytes))
    if rnd.random() < 0.5:
        edits.append(("", lambda folder, rnd: _fix_sha(folder)))
    if rnd.random() < 0.1:
        edits.append((".run.json.abc123.json", lambda p, rnd: p.write_text("{")))
    return edits


# -- argv -------------------------------------------------------------------------------------

POLICY_TOKENS = ["grid", "tomax", "optimal", "random", "run", "unfinished", "path:0,0;1,0",
                 "path:" + ";".join(["2,7"] * 16), "path:x", "path:/nonexistent", "nosuch",
                 "runs/none", "", "-"]
START_TOKENS = ["upwind", "downwind", "crosswind", "0,0", "9,9", "10,0", "-1,5", "a,b", " 3 , 4 ",
                "upwind" + "x" * 300, "", "2,7"]
PATH_TOKENS = ["out.csv", "out.png", "out.pdf", "out.svg", "out.jpg", "-", "log.csv", "dir",
               "missing/out.csv", "x" * 300 + ".png", "/dev/null", "out", ".", "run"]


def cli_argv(rnd: random.Random, parser) -> list:
    """A random argument list for one command, built from its parser's flags."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands = [c for c in sub.choices if c != "sweep"]
    cmd = rnd.choice(commands + ["nosuch"])
    if cmd == "nosuch":
        return [rnd.choice(["nosuch", "", "--x", "trian"])]
    sp = sub.choices[cmd]
    argv = [cmd]
    for action in sp._actions:
        if action.dest in ("help",):
            continue
        positional = not action.option_strings
        if not positional and rnd.random() < 0.55 and not action.required:
            continue
        if action.nargs == 0:
            if not positional:
                argv.append(action.option_strings[0])
            continue
        value = _token_for(rnd, action.dest, action.choices)
        argv += [value] if positional else [action.option_strings[0], value]
    if rnd.random() < 0.1:
        argv.append(rnd.choice(["--no-such-flag", "extra", "--json=1"]))
    if cmd == "train":
        argv.append("--quiet")
        if "--episodes" not in argv:
            argv += ["--episodes", rnd.choice(["200", "1000", "abc", "10" + "0" * 12])]
        if "--batch" not in argv:
            argv += ["--batch", "100"]
    if cmd == "evaluate" and "--flights" not in argv:
        argv += ["--flights", "10"]
    if cmd == "reproduce":  # never a whole reproduction: always into a refused folder
        argv += ["--out", rnd.choice(["dir", "log.csv", "-", "x" * 300, "run"])]
        argv = [a for a in argv if a != "--force"]
    return argv


def _token_for(rnd: random.Random, dest: str, choices) -> str:
    if choices and rnd.random() < 0.7:
        return rnd.choice(list(choices))
    if dest == "policy":
        return rnd.choice(POLICY_TOKENS)
    if dest == "start":
        return rnd.choice(START_TOKENS)
    if dest in ("out", "plot", "log", "log_map", "file"):
        return rnd.choice(PATH_TOKENS)
    if dest == "scenario":
        return rnd.choice(["paper", "scen.toml", "missing.toml", "log.csv", "dir", "-"])
    if dest in ("episodes",):
        return rnd.choice(["1", "200", "1,000", "0", "-3", "10" + "0" * 12, "1" * 30, "1e3",
                           "nan", "1,50,0", "1_000"])
    if dest in ("flights",):
        return rnd.choice(["1", "5", "20", "0", "-1", "10" + "0" * 18, "1" * 40, "1e2", "x"])
    if dest in ("batch", "checkpoint_every"):
        return rnd.choice(["1", "50", "100", "0", "-1", "1e9", "10" + "0" * 15])
    return rnd.choice(WEIRD_NUMBERS + ["250", "100", "0.5", "12", "59.9,10.7", "91,0",
                                       "CO2", "co2_ppm"])


# -- the cases --------------------------------------------------------------------------------

def build_case(i: int, seed: int, templates: Path, parser) -> Case:
    rnd = random.Random(f"fluxpilot-fuzz-{seed}-{i}")
    family = FAMILIES[i % len(FAMILIES)]
    log_text = (templates / "log.csv").read_text()
    if family == "toml":
        files = {"scen.toml": scenario_toml(rnd), "log.csv": log_text.encode()}
        policy = rnd.choice(["grid", "tomax", "optimal", "random"])
        argv = rnd.choice([
            ["scenario", "--scenario", "scen.toml", "--json"],
            ["field", "--scenario", "scen.toml", "--json"],
            ["field", "--scenario", "scen.toml"],
            ["policy", policy, "--start", rnd.choice(["upwind", "0,0", "1,1"]), "--scenario",
             "scen.toml", "--json"],
            ["evaluate", policy, "--start", rnd.choice(["upwind", "downwind", "0,0"]),
             "--scenario", "scen.toml", "--flights", "6", "--json"],
            ["simulate", policy, "--start", "0,0", "--flux", rnd.choice(["250", "1e-3", "1e6"]),
             "--scenario", "scen.toml", "--out", "sim.csv"],
            ["train", "--reward", rnd.choice(["crps", "kl", "entropy"]), "--scenario",
             "scen.toml", "--episodes", "200", "--batch", "100", "--out", "run", "--quiet",
             "--json"],
            ["infer", "log.csv", "--scenario", "scen.toml", "--json"],
            ["plan", policy, "--start", "0,0", "--scenario", "scen.toml"],
        ])
        return Case(family, argv, files=files, outputs=("sim.csv",))
    if family == "csv":
        data = fuzz_log(rnd, log_text if rnd.random() < 0.8 else
                        (templates / "partial.csv").read_text())
        argv = rnd.choice([
            ["infer", "flight.csv", "--json"], ["infer", "flight.csv"],
            ["infer", "flight.csv", "--sequential", "--json"],
            ["infer", "flight.csv", "--format", rnd.choice(["fluxpilot", "gasflux"]), "--json"],
            ["infer", "-", "--json"],
            ["next", rnd.choice(["optimal", "run", "grid"]), "--log", "flight.csv", "--json"],
            ["next", "run", "--log", "flight.csv"],
        ])
        stdin = data if "-" in argv else None
        return Case(family, argv, files={"flight.csv": data}, copies={"run": "run"},
                    stdin=stdin)
    if family == "cli":
        argv = cli_argv(rnd, parser)
        files = {"scen.toml": b"[weather]\nwind_speed_m_s = 6.0\n", "log.csv": log_text.encode(),
                 "dir/keep.txt": b"x"}
        return Case(family, argv, files=files, copies={"run": "run", "unfinished": "unfinished"},
                    outputs=("out.csv",))
    template = rnd.choice(["run", "unfinished"])
    argv = rnd.choice([
        ["policy", "r", "--start", "upwind", "--json"],
        ["evaluate", "r", "--start", "downwind", "--flights", "8", "--json"],
        ["plan", "r", "--start", "upwind"],
        ["next", "r", "--log", "log.csv", "--json"],
        ["simulate", "r", "--start", "0,0", "--flux", "100", "--out", "s.csv"],
        ["train", "--resume", "--out", "r", "--episodes", "1500", "--quiet", "--json"],
        ["train", "--reward", "kl", "--out", "r", "--episodes", "1000", "--batch", "500",
         "--epsilon-decay", "0.999", "--quiet"],
    ])
    edits = [(f"r/{name}" if name else "r", fn) for name, fn in run_edits(rnd, template)]
    return Case(family, argv, files={"log.csv": log_text.encode()}, copies={"r": template},
                edits=edits, outputs=("s.csv",))


def materialise(case: Case, folder: Path, templates: Path, rnd: random.Random) -> None:
    for rel, data in case.files.items():
        p = folder / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    for rel, name in case.copies.items():
        shutil.copytree(templates / name, folder / rel)
    for rel, fn in case.edits:
        fn(folder / rel, rnd)


# -- judging ----------------------------------------------------------------------------------

def judge(case: Case, code, out: str, err: str, folder: Path, exc: str | None) -> str:
    """The outcome: "ok", "refused", or what went wrong."""
    if exc is not None:
        return "traceback"
    if "Traceback (most recent call last)" in err:
        return "traceback"
    if code not in (0, 2, 3):
        return f"exit {code}"
    if code == 2:
        lines = [ln for ln in err.splitlines() if ": warning: " not in ln and ln.strip()]
        if len(lines) != 1 or "error" not in lines[0]:
            return "refusal not one line"
        return "refused"
    if code == 3:
        return "refused"
    if "--json" in case.argv:
        try:
            json.loads(out, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
        except ValueError:
            return "invalid JSON"
    texts = [out]
    for name in case.outputs:
        p = folder / name
        if p.is_file() and p.stat().st_size < 50_000_000:
            texts.append(p.read_text(errors="replace"))
    if any(_NAN_TEXT.search(t) for t in texts):
        return "NaN or infinity in an output"
    return "ok"


def run_in_process(case: Case, folder: Path) -> tuple:
    from fluxpilot.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    old_stdin, old_cwd = sys.stdin, os.getcwd()
    exc = None
    code = None
    try:
        os.chdir(folder)
        sys.stdin = io.TextIOWrapper(io.BytesIO(case.stdin or b""))
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in case.argv])
            except SystemExit as e:  # argparse
                code = e.code if isinstance(e.code, int) else 2
    except _Timeout:
        raise
    except BaseException as e:  # noqa: BLE001 - anything escaping main is the finding
        import traceback
        exc = "".join(traceback.format_exception(e))[-2000:]
    finally:
        sys.stdin = old_stdin
        os.chdir(old_cwd)
    return code, out.getvalue(), err.getvalue(), exc


class _Timeout(Exception):
    pass


class _GeneratorError(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout()


def worker(indices: list, seed: int, templates: Path, results: Path) -> None:
    """Run cases in this process, one JSON line per case into ``results``."""
    from fluxpilot.cli.main import build_parser

    parser = build_parser()
    signal.signal(signal.SIGALRM, _alarm)
    with open(results, "a", encoding="utf-8") as fh:
        for i in indices:
            folder = Path(tempfile.mkdtemp(prefix=f"case{i}-"))
            t = time.perf_counter()
            case = Case(FAMILIES[i % len(FAMILIES)], [])
            try:
                try:
                    case = build_case(i, seed, templates, parser)
                    materialise(case, folder, templates, random.Random(f"edit-{seed}-{i}"))
                except Exception as e:  # noqa: BLE001 - a bug of this script, not fluxpilot's
                    raise _GeneratorError(repr(e)) from None
                signal.alarm(CASE_TIMEOUT_S)
                try:
                    code, out, err, exc = run_in_process(case, folder)
                    outcome = judge(case, code, out, err, folder, exc)
                finally:
                    signal.alarm(0)
            except _Timeout:
                code, out, err, exc, outcome = None, "", "", None, "timeout"
            except _GeneratorError as e:
                code, out, err, exc, outcome = None, "", str(e), None, "generator error"
            finally:
                shutil.rmtree(folder, ignore_errors=True)
            fh.write(json.dumps({"case": i, "family": case.family, "argv": case.argv,
                                 "outcome": outcome, "code": code, "seconds":
                                 round(time.perf_counter() - t, 3),
                                 "err": (exc or err)[-600:], "out": out[-300:]}) + "\n")
            fh.flush()


def subprocess_case(i: int, seed: int, templates: Path, parser) -> dict:
    """One case through ``python -m fluxpilot`` in its own process (crashes show as signals)."""
    folder = Path(tempfile.mkdtemp(prefix=f"sub{i}-"))
    case = Case(FAMILIES[i % len(FAMILIES)], [])
    try:
        try:
            case = build_case(i, seed, templates, parser)
            materialise(case, folder, templates, random.Random(f"edit-{seed}-{i}"))
        except Exception as e:  # noqa: BLE001 - a bug of this script, not fluxpilot's
            return {"case": i, "family": case.family, "argv": case.argv,
                    "outcome": "generator error", "code": None, "err": repr(e),
                    "subprocess": True}
        try:
            r = subprocess.run([sys.executable, "-m", "fluxpilot", *map(str, case.argv)],
                               input=case.stdin or b"", capture_output=True, cwd=folder,
                               timeout=CASE_TIMEOUT_S * 2)
            code, out, err = r.returncode, r.stdout.decode(errors="replace"), \
                r.stderr.decode(errors="replace")
            outcome = "crash (signal %d)" % -code if code < 0 else \
                judge(case, code, out, err, folder, None)
        except subprocess.TimeoutExpired:
            code, err, outcome = None, "", "timeout"
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return {"case": i, "family": case.family, "argv": case.argv, "outcome": outcome,
            "code": code, "err": err[-600:], "subprocess": True}


def make_templates(folder: Path) -> None:
    """A complete run, an interrupted one (with a checkpoint) and a simulated log."""
    from fluxpilot.cli.main import main
    from fluxpilot.config import PAPER
    from fluxpilot.agents.qlearning import QLearningConfig, TrainingInterrupted
    from fluxpilot.experiments.runs import RunFolder, run_training
    from fluxpilot.experiments.signals import StopRequest

    folder.mkdir(parents=True, exist_ok=True)
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["train", "--reward", "kl", "--episodes", "1000", "--batch", "500",
                     "--epsilon-decay", "0.999", "--out", str(folder / "run"), "--quiet"]) == 0
        assert main(["simulate", "optimal", "--start", "upwind", "--flux", "250", "--out",
                     str(folder / "log.csv")]) == 0
    lines = (folder / "log.csv").read_text().splitlines(keepends=True)
    (folder / "partial.csv").write_text("".join(lines[:61]))
    stop = StopRequest()

    class StopAfter:  # a progress sink that asks the training to stop after 1000 episodes
        def update(self, done, **kw):
            if done >= 1000:
                stop.set(signal.SIGINT)

        def close(self, *a):
            pass

    unfinished = RunFolder(folder / "unfinished")
    unfinished.prepare(force=False)
    try:
        run_training(unfinished, PAPER, QLearningConfig(reward="kl", episodes=3000, batch=500,
                                                        epsilon_decay=0.999),
                     progress=StopAfter(), stop=stop)
    except TrainingInterrupted:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=argtypes.positive_int, default=2000)
    ap.add_argument("--seed", type=argtypes.seed, default=0)
    ap.add_argument("--workers", type=argtypes.positive_int, default=2)
    ap.add_argument("--subprocess-every", type=argtypes.positive_int, default=25)
    ap.add_argument("--case", type=argtypes.non_negative_int, default=None,
                    help="replay one case, verbosely")
    ap.add_argument("--show-refusals", type=argtypes.non_negative_int, default=0, metavar="N",
                    help="print N refusal messages (a sample, to read what users would see)")
    ap.add_argument("--worker", nargs=3, metavar=("INDICES", "TEMPLATES", "RESULTS"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        idx, templates, results = args.worker
        worker([int(x) for x in idx.split(",") if x], args.seed, Path(templates),
               Path(results))
        return
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        templates = tmp / "templates"
        make_templates(templates)
        if args.case is not None:
            from fluxpilot.cli.main import build_parser
            case = build_case(args.case, args.seed, templates, build_parser())
            print("argv:", case.argv)
            folder = tmp / "case"
            folder.mkdir()
            materialise(case, folder, templates, random.Random(f"edit-{args.seed}-{args.case}"))
            code, out, err, exc = run_in_process(case, folder)
            print("exit", code, "->", judge(case, code, out, err, folder, exc))
            print("stdout:", out[-2000:])
            print("stderr:", (exc or err)[-3000:])
            return
        records = _run_workers(list(range(args.cases)), args, templates, tmp)
        from fluxpilot.cli.main import build_parser
        parser = build_parser()
        sample = list(range(0, args.cases, args.subprocess_every))
        records += [subprocess_case(i, args.seed, templates, parser) for i in sample]
    _summary(records, args, time.perf_counter() - t0)


def _run_workers(indices: list, args, templates: Path, tmp: Path) -> list:
    """In-process cases in ``args.workers`` processes; a worker killed by a signal is a crash
    of the case it was running, and a fresh worker takes the rest."""
    shards = [indices[w::args.workers] for w in range(args.workers)]
    records: list = []
    procs = {}

    def start(w, todo):
        res = tmp / f"results-{w}-{len(records)}-{time.time_ns()}.jsonl"
        p = subprocess.Popen([sys.executable, __file__, "--seed", str(args.seed), "--worker",
                              ",".join(map(str, todo)), str(templates), str(res)])
        procs[w] = (p, todo, res)

    for w, shard in enumerate(shards):
        if shard:
            start(w, shard)
    while procs:
        time.sleep(0.5)
        for w, (p, todo, res) in list(procs.items()):
            if p.poll() is None:
                continue
            got = [json.loads(line) for line in res.read_text().splitlines()] \
                if res.exists() else []
            records += got
            del procs[w]
            done = {r["case"] for r in got}
            rest = [i for i in todo if i not in done]
            if p.returncode != 0 and rest:
                crashed = rest[0]
                records.append({"case": crashed, "family": FAMILIES[crashed % len(FAMILIES)],
                                "argv": None, "outcome": f"crash (worker exit {p.returncode})",
                                "code": p.returncode, "err": ""})
                rest = rest[1:]
            if rest:
                start(w, rest)
    return records


def _summary(records: list, args, seconds: float) -> None:
    from collections import Counter

    inproc = [r for r in records if not r.get("subprocess")]
    sub = [r for r in records if r.get("subprocess")]
    good = {"ok", "refused"}
    print(f"fuzzed {len(inproc)} inputs in-process (seed {args.seed}) and {len(sub)} of them "
          f"again as subprocesses, {seconds:.0f} s")
    for fam in FAMILIES:
        c = Counter(r["outcome"] for r in inproc if r["family"] == fam)
        print(f"  {fam:>5}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    c = Counter(r["outcome"] for r in sub)
    print("  subprocess sample: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    refusals = [r for r in inproc if r["outcome"] == "refused"]
    for r in random.Random(0).sample(refusals, min(args.show_refusals, len(refusals))):
        print(f"    refusal #{r['case']} {r['family']}: "
              + r["err"].strip().splitlines()[-1][:300] if r["err"].strip() else "")
    bad = [r for r in records if r["outcome"] not in good]
    kinds = Counter(r["outcome"].split(" (")[0] for r in bad)
    print(f"tracebacks {kinds.get('traceback', 0)}, crashes {kinds.get('crash', 0)}, "
          f"NaN/infinity with exit 0 {kinds.get('NaN or infinity in an output', 0)}, "
          f"invalid JSON {kinds.get('invalid JSON', 0)}, refusals not one line "
          f"{kinds.get('refusal not one line', 0)}, other {sum(kinds.values()) - sum(kinds.get(k, 0) for k in ('traceback', 'crash', 'NaN or infinity in an output', 'invalid JSON', 'refusal not one line'))}")
    slow = sorted(inproc, key=lambda r: -r.get("seconds", 0))[:3]
    print("slowest cases: " + "; ".join(f"#{r['case']} {r.get('seconds', 0):.1f} s" for r in slow))
    for r in sorted(bad, key=lambda r: r["case"])[:60]:
        print(f"--- case {r['case']} ({r['family']}{', subprocess' if r.get('subprocess') else ''}):"
              f" {r['outcome']}, exit {r['code']}\n    argv {r['argv']}\n    "
              + r["err"].strip().replace("\n", "\n    ")[-800:])
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
